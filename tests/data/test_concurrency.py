"""Two builds of one dataset at once, and a cache that cannot be written."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
BUILD = (
    "from plcql_ray.data.cache import ensure_dataset; "
    "print(ensure_dataset('mpe/spread', 'random', transitions=3000, progress=False))"
)


def test_two_builds_at_once_one_builds_one_waits_same_dataset(tmp_path):
    env = {**os.environ, "PLCQL_RAY_CACHE": str(tmp_path / "cache")}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", BUILD],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-1000:] for o in outs]
    text = "".join(o[0] for o in outs)
    assert text.count("building the mpe/spread/random dataset") == 1
    assert "built by another process meanwhile" in text
    paths = {o[0].strip().splitlines()[-1] for o in outs}
    assert len(paths) == 1
    from plcql_ray.data.validate import validate_dataset

    validate_dataset(paths.pop())  # raises on anything wrong


def test_unwritable_cache_is_a_clear_error():
    env = {**os.environ, "PLCQL_RAY_CACHE": "/proc/plcql-no-such-place"}
    p = subprocess.run(
        [sys.executable, "-m", "plcql_ray.train", "--dry-run"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0  # a dry run builds nothing
    p = subprocess.run(
        [sys.executable, "-c", BUILD],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode != 0
    assert "cannot write" in p.stderr and "PLCQL_RAY_CACHE" in p.stderr


@pytest.mark.parametrize(
    "cmd", [["-m", "plcql_ray.data", "build", "--task", "mpe/spread", "--quality", "random"]]
)
def test_unwritable_cache_from_the_cli_is_one_line(cmd):
    env = {**os.environ, "PLCQL_RAY_CACHE": "/proc/plcql-no-such-place"}
    p = subprocess.run(
        [sys.executable, *cmd], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 2, p.stderr[-1500:]
    assert p.stderr.strip().startswith("error:") and "cannot write" in p.stderr


def _small_tmpfs(path: Path, size: str) -> bool:
    """A tmpfs of ``size`` at ``path`` (a real filesystem that fills up), where allowed."""
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    return r.returncode == 0


@pytest.fixture
def full_disk(tmp_path):
    mnt = tmp_path / "small"
    if not _small_tmpfs(mnt, "256k"):
        pytest.skip("mounting a tmpfs needs root (CI and the dev machine have it)")
    yield mnt
    subprocess.run(["umount", str(mnt)], capture_output=True)


def test_full_disk_dataset_build_is_a_clear_error_and_keeps_nothing(full_disk):
    env = {**os.environ, "PLCQL_RAY_CACHE": str(full_disk / "cache")}
    build = BUILD.replace("transitions=3000", "transitions=20000")
    p = subprocess.run(
        [sys.executable, "-c", build],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode != 0
    assert "cannot write the dataset (No space left on device)" in p.stderr
    assert "nothing was kept" in p.stderr
    from plcql_ray.data.cache import is_complete

    data = full_disk / "cache" / "datasets" / "mpe-spread"
    assert not any(is_complete(d) for d in data.iterdir()) if data.exists() else True
    assert not any(".tmp-" in d.name for d in data.iterdir()) if data.exists() else True
