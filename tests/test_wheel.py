"""The package installs anywhere: the wheel, installed into a fresh virtual environment
outside the checkout, has every console script and the shipped sweep and experiment
files by name.

The new environment gets the dependencies from this one's site-packages (a ``.pth``
file) and only the wheel itself is installed, so the test needs no download beyond the
build backend (setuptools, fetched by the build's isolated environment)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = (
    "plcql-train",
    "plcql-tune",
    "plcql-experiments",
    "plcql-data",
    "plcql-bench",
    "plcql-evaluate",
    "plcql-export",
)


def _uv() -> str | None:
    here = Path(sys.executable).parent / "uv"
    return str(here) if here.exists() else shutil.which("uv")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    uv = _uv()
    cmd = (
        [uv, "build", "--wheel", "-q", "-o", str(out), str(ROOT)]
        if uv
        else [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out), str(ROOT)]
    )
    subprocess.run(cmd, check=True, cwd=out, timeout=600)
    [whl] = out.glob("plcql_ray-*.whl")
    return whl


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    env_dir = tmp_path_factory.mktemp("venv") / "env"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True)
    py = env_dir / "bin" / "python"
    site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    )
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (Path(site.stdout.strip()) / "_deps.pth").write_text("\n".join(sorted(deps)) + "\n")
    uv = _uv()
    cmd = (
        [uv, "pip", "install", "-q", "--python", str(py), "--no-deps", str(wheel)]
        if uv
        else [str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)]
    )
    subprocess.run(cmd, check=True, timeout=300)
    return env_dir


def test_wheel_carries_the_shipped_files(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in [*ROOT.glob("experiments/**/*.yaml"), *ROOT.glob("tune_configs/*.yaml")]:
        assert f"plcql_ray/_files/{f.relative_to(ROOT).as_posix()}" in names, f
    assert not any(n.startswith("tests/") for n in names)
    entry = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    scripts = zipfile.ZipFile(wheel).read(entry).decode()
    for s in SCRIPTS:
        assert f"{s} = " in scripts


def _start(venv: Path, cwd: Path, *cmd: str) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["PLCQL_RAY_RESULTS"] = str(cwd / "results")
    exe = str(venv / "bin" / cmd[0])
    return subprocess.Popen(
        [exe, *cmd[1:]], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _done(p: subprocess.Popen) -> tuple[int, str, str]:
    out, err = p.communicate(timeout=300)
    return p.returncode, out, err


def test_installed_wheel_runs_outside_the_checkout(venv, tmp_path):
    # started together (each is mostly imports), read in turn
    where = _start(
        venv,
        tmp_path,
        "python",
        "-c",
        "import plcql_ray.experiments.spec as s; "
        "print(s.__file__); print(s.find_experiment('paper/ablation_spread'))",
    )
    helps = {s: _start(venv, tmp_path, s, "--help") for s in SCRIPTS}
    dry = _start(venv, tmp_path, "plcql-train", "--dry-run")
    sweep = _start(venv, tmp_path, "plcql-tune", "smoke", "--dry-run")
    config = _start(venv, tmp_path, "plcql-train", "--config", "mpe_spread", "--dry-run")
    missing = _start(venv, tmp_path, "plcql-experiments", "run", "nope", "--plan")

    rc, out, err = _done(where)
    assert rc == 0, err
    module, found = out.split()
    assert Path(module).is_relative_to(venv), module  # the wheel's copy, not the checkout's
    assert found.endswith("plcql_ray/_files/experiments/paper/ablation_spread.yaml")
    assert Path(found).is_relative_to(venv)
    for s, p in helps.items():
        rc, out, err = _done(p)
        assert rc == 0 and "usage:" in out, f"{s} --help: {err[-2000:]}"
    rc, out, err = _done(dry)
    assert rc == 0 and "mpe/spread" in out, err[-3000:]
    rc, out, err = _done(sweep)  # a sweep by name, its defaults: file beside it
    assert rc == 0, err[-3000:]
    assert "_files/tune_configs/smoke.yaml" in out and "trials: 4" in out
    rc, out, err = _done(config)  # a training configuration by name
    assert rc == 0 and "task: mpe/spread, quality: random" in out, err[-3000:]
    rc, out, err = _done(missing)
    assert rc == 2, err
    assert "no such experiment file; by name:" in err and "paper/ablation_spread" in err

    rc, out, err = _done(_start(venv, tmp_path, "plcql-experiments", "run", "smoke", "--plan"))
    assert rc == 0, err[-3000:]
    assert "_files/experiments/smoke.yaml" in out and "total" in out

    # nothing was written where the user stood
    assert sorted(p.name for p in tmp_path.iterdir()) == []
