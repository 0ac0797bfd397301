"""The package's layers: imports point down only, at module level or inside functions.

    core < envs, storage (object storage) < behaviour (policies, store, rollouts, the
    trainer and pipeline) < data < evaluation < algorithm < entry points (train, tune,
    bench, data CLI)

checked per module, and per package too (no two packages import each other).

and plcql_ray/core never imports Ray.
"""

import ast
import pathlib
import subprocess
import sys

PKG = pathlib.Path(__file__).parents[1] / "plcql_ray"
CORE = PKG / "core"

# module (dotted, without "plcql_ray.") or package prefix -> layer; the most specific wins
LAYERS = {
    "paths": 0,
    "defaults": 0,
    "errors": 0,
    "core": 1,
    "envs": 2,
    "storage": 2,
    "behaviour.policy": 3,
    "behaviour.store": 3,
    "behaviour.rollout": 3,
    "behaviour": 3,
    "data": 4,
    "evaluation": 6,
    "render": 6,
    "algorithm": 7,
    "ray_setup": 7,
    "policy": 7,
    "runstate": 7,
    "tracking": 7,
    "tracking_tune": 7,
    "train": 8,
    "train_run": 8,
    "train_loop": 8,
    "tune": 8,
    "bench": 8,
    "soak": 8,
    "data.__main__": 8,
    "experiments": 8,
    "evaluate": 8,
    "export": 8,
}


def layer_of(module: str) -> int:
    parts = module.split(".")
    for i in range(len(parts), 0, -1):
        key = ".".join(parts[:i])
        if key in LAYERS:
            return LAYERS[key]
    raise KeyError(f"no layer for plcql_ray.{module}: add it to LAYERS")


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(PKG).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: pathlib.Path):
    """(line, imported plcql_ray module) for every import anywhere in the file."""
    here = _module_name(path).split(".")
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("plcql_ray."):
                    yield node.lineno, a.name[len("plcql_ray.") :]
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:  # relative import
                base = here if is_pkg else here[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join([*base, mod] if mod else base)
            elif mod.startswith("plcql_ray."):
                mod = mod[len("plcql_ray.") :]
            elif mod == "plcql_ray":
                mod = ""
            else:
                continue
            for a in node.names:  # `from plcql_ray.data import collect` imports a module
                sub = f"{mod}.{a.name}" if mod else a.name
                yield (
                    node.lineno,
                    sub
                    if (PKG / (sub.replace(".", "/") + ".py")).exists()
                    or (PKG / sub.replace(".", "/")).is_dir()
                    else mod,
                )


def test_every_import_points_down_the_layers():
    offenders = []
    for f in sorted(PKG.rglob("*.py")):
        me = _module_name(f)
        if not me:
            continue
        mine = layer_of(me)
        for line, other in _imports(f):
            if not other or other == me or me.startswith(other + ".") and f.name == "__init__.py":
                continue
            if layer_of(other) > mine:
                offenders.append(
                    f"plcql_ray/{f.relative_to(PKG)}:{line} imports "
                    f"plcql_ray.{other} (layer {layer_of(other)} > {mine})"
                )
    assert not offenders, "\n".join(offenders)


def test_no_two_packages_import_each_other():
    edges = set()
    for f in PKG.rglob("*.py"):
        me = _module_name(f)
        if not me or f.parent == PKG:
            continue
        mine = me.split(".")[0]
        for _, other in _imports(f):
            top = other.split(".")[0] if other else ""
            if top and top != mine and (PKG / top).is_dir():
                edges.add((mine, top))
    both = sorted((a, b) for a, b in edges if (b, a) in edges and a < b)
    assert not both, f"packages importing each other: {both}"


def test_the_layer_table_knows_every_module():
    for f in PKG.rglob("*.py"):
        me = _module_name(f)
        if me:
            layer_of(me)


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


def _module_graph() -> dict[str, set[str]]:
    """Module -> the modules of its own package it imports (anywhere in the file)."""
    graph: dict[str, set[str]] = {}
    for f in PKG.rglob("*.py"):
        me = _module_name(f)
        if not me or "." not in me:
            continue
        pkg = me.rsplit(".", 1)[0] if f.name != "__init__.py" else me
        for _, other in _imports(f):
            if (
                other
                and other != me
                and other.startswith(pkg + ".")
                and (PKG / (other.replace(".", "/") + ".py")).exists()
            ):
                graph.setdefault(me, set()).add(other)
    return graph


def test_no_import_cycle_between_the_modules_of_a_package():
    graph = _module_graph()
    cycles = []

    def visit(node, path, on_path, done):
        on_path.add(node)
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt in on_path:
                cycles.append(" -> ".join(path[path.index(nxt) :] + [nxt]))
            elif nxt not in done:
                visit(nxt, path, on_path, done)
        path.pop()
        on_path.discard(node)
        done.add(node)

    done: set[str] = set()
    for node in sorted(graph):
        if node not in done:
            visit(node, [], set(), done)
    assert not cycles, "\n".join(cycles)


# ---- the code's shape ---------------------------------------------------------------------
MAX_FUNCTION_LINES = 100

# a named tuple's public methods carry an underscore so as not to clash with its fields
NAMEDTUPLE_API = {"_replace", "_asdict", "_fields", "_make"}
# ``obj._name`` on objects this package does not own, each with its reason
PRIVATE_ALLOWED = {
    ("core/algorithm.py", "torch._foreach_lerp_"): "torch's one-kernel Polyak over a list",
    ("envs/smax.py", "self._env._env"): "jaxmarl's wrapped environment (no public accessor)",
}


def _sources():
    for p in sorted(PKG.rglob("*.py")):
        yield p.relative_to(PKG).as_posix(), ast.parse(p.read_text())


def test_no_function_is_longer_than_a_hundred_lines():
    long = [
        f"{rel}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
        for rel, tree in _sources()
        for n in ast.walk(tree)
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
        and n.end_lineno - n.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not long, "\n".join(long)


def test_no_private_attribute_is_read_across_objects():
    """``x._name`` only on ``self``, ``cls`` or ``super()``: another object's private parts
    (another module's classes above all) are reached through their public interface."""
    bad = []
    for rel, tree in _sources():
        for n in ast.walk(tree):
            if (
                not (
                    isinstance(n, ast.Attribute)
                    and n.attr.startswith("_")
                    and not n.attr.startswith("__")
                )
                or n.attr in NAMEDTUPLE_API
            ):
                continue
            v = n.value
            if (isinstance(v, ast.Name) and v.id in ("self", "cls")) or (
                isinstance(v, ast.Call) and isinstance(v.func, ast.Name) and v.func.id == "super"
            ):
                continue
            if (rel, ast.unparse(n)) not in PRIVATE_ALLOWED:
                bad.append(f"{rel}:{n.lineno} {ast.unparse(n)}")
    assert not bad, "\n".join(bad)


def test_no_module_imports_another_modules_private_names():
    bad = [
        f"{rel}:{n.lineno} from {n.module} import {a.name}"
        for rel, tree in _sources()
        for n in ast.walk(tree)
        if isinstance(n, ast.ImportFrom) and (n.module or "").startswith("plcql_ray")
        for a in n.names
        if a.name.startswith("_") and not a.name.startswith("__")
    ]
    assert not bad, "\n".join(bad)


def test_the_code_passes_ruff_check_and_format():
    """``make lint`` in the default suite: ruff's rules (pyproject.toml) and its format."""
    root = PKG.parent
    for cmd in (["check", "plcql_ray", "tests"], ["format", "--check", "plcql_ray", "tests"]):
        p = subprocess.run(
            [sys.executable, "-m", "ruff", *cmd], cwd=root, capture_output=True, text=True
        )
        assert p.returncode == 0, f"ruff {' '.join(cmd)}:\n{p.stdout[-3000:]}{p.stderr[-2000:]}"
