"""Finding the cluster to join: a `ray start` address that no longer answers is skipped."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from plcql_ray import ray_setup


def test_a_dead_recorded_cluster_is_not_joined(monkeypatch, capsys):
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        dead = f"127.0.0.1:{s.getsockname()[1]}"
    monkeypatch.setattr("ray._private.utils.read_ray_address", lambda *a, **k: dead)
    assert ray_setup._ray_start_cluster_address() is None
    assert "does not answer" in capsys.readouterr().out


def test_a_live_recorded_cluster_is_joined(monkeypatch):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        live = f"127.0.0.1:{s.getsockname()[1]}"
        monkeypatch.setattr("ray._private.utils.read_ray_address", lambda *a, **k: live)
        assert ray_setup._ray_start_cluster_address() == live


@pytest.mark.ray
def test_a_job_starts_locally_beside_a_dead_recorded_cluster():
    """What CI hit: a killed `ray start` cluster's address left in ray_current_cluster.
    ray.init(num_cpus=...) without address="local" reads that file itself and refuses."""
    # a short temp root of its own: Ray's socket paths must stay under 108 bytes
    root = Path(tempfile.mkdtemp(prefix="plcql-rt-"))
    ray_tmp = root / "ray"
    ray_tmp.mkdir()
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        (ray_tmp / "ray_current_cluster").write_text(f"127.0.0.1:{s.getsockname()[1]}")
    env = {**os.environ, "RAY_TMPDIR": str(root), "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    code = (
        "import ray; from plcql_ray import ray_setup; "
        "print('mode', ray_setup.connect(local_cpus=2)); "
        "print('cpus', ray.cluster_resources()['CPU']); ray.shutdown()"
    )
    try:
        r = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "does not answer" in r.stdout
    assert "mode local" in r.stdout
    assert float(r.stdout.split("cpus")[1].split()[0]) >= 2


def test_address_local_starts_its_own_instance_without_looking_for_one(monkeypatch):
    """--address local: never the recorded cluster (another job's instance), always a
    local one with the job's CPUs."""
    import ray

    calls = []
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.1:6379")
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kw: calls.append(kw))
    monkeypatch.setattr(
        ray_setup, "_ray_start_cluster_address", lambda: pytest.fail("looked for a running cluster")
    )
    assert ray_setup.connect("local", local_cpus=5) == "local"
    assert calls and calls[0]["address"] == "local" and calls[0]["num_cpus"] >= 5
