"""The architecture's one hard rule: plcql_ray/core never imports Ray."""

import ast
import pathlib
import subprocess
import sys

CORE = pathlib.Path(__file__).parents[1] / "plcql_ray" / "core"


def test_core_sources_never_import_ray():
    offenders = []
    for f in CORE.rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            offenders += [f"{f.name}: {n}" for n in names if n == "ray" or n.startswith("ray.")]
    assert not offenders, offenders


def test_importing_core_does_not_load_ray():
    code = "import sys, plcql_ray.core; print('ray' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
