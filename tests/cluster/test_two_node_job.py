"""A real two-node Ray cluster on this machine and a real `ray job submit` of the trainer."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import cmdline_matches, kill_processes

ROOT = Path(__file__).parents[2]
pytestmark = [pytest.mark.ray, pytest.mark.timeout(900)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def two_node_cluster(tmp_path):
    """`ray start --head` plus a second node (`ray start --address`), token auth on."""
    ray_bin = str(Path(sys.executable).parent / "ray")
    port, dash = _free_port(), _free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)

    def agent_ports():  # each node's agents on free ports: another Ray instance on this
        # machine (a user's run) holds the default ones, and its agents must not be hit
        return [
            f"--dashboard-agent-listen-port={_free_port()}",
            f"--dashboard-agent-grpc-port={_free_port()}",
            f"--runtime-env-agent-port={_free_port()}",
            f"--metrics-export-port={_free_port()}",
        ]

    head = subprocess.run(
        [
            ray_bin,
            "start",
            "--head",
            f"--port={port}",
            "--num-cpus=3",
            *agent_ports(),
            f"--dashboard-port={dash}",
            "--dashboard-host=127.0.0.1",
            "--disable-usage-stats",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=180,
    )
    assert head.returncode == 0, head.stdout + head.stderr
    env_token = {**env, "RAY_AUTH_MODE": "token"}  # Ray 2.60: token auth is on for --head
    worker = subprocess.run(
        [ray_bin, "start", f"--address=127.0.0.1:{port}", "--num-cpus=2", *agent_ports()],
        capture_output=True,
        text=True,
        env=env_token,
        timeout=180,
    )
    assert worker.returncode == 0, worker.stdout + worker.stderr
    try:
        yield {"ray": ray_bin, "dashboard": f"http://127.0.0.1:{dash}", "env": env_token}
    finally:
        # this cluster's processes only (every one names its GCS port): `ray stop` would
        # stop every Ray instance on the machine, a user's training run included
        # (the node IP Ray records may be the machine's, not 127.0.0.1: match the port)
        kill_processes(cmdline_matches(rf"(:|gcs_server_port=){port}\b"))
        # and the address `ray start` recorded, so later jobs do not try to join it
        from ray._private.utils import get_ray_address_file

        rec = Path(get_ray_address_file(None))
        try:
            if rec.read_text().strip().endswith(f":{port}"):
                rec.unlink()
        except OSError:
            pass


@pytest.mark.slow  # a real two-node cluster and ray job submit, ~80 s: make test-all
def test_job_submit_two_learners_on_two_nodes(two_node_cluster, spread_dataset, tmp_path):
    c = two_node_cluster
    out = tmp_path / "job-out"
    # No --working-dir here: both Ray nodes of this test share one machine and so one
    # session directory, and the second node's runtime-env agent re-extracts the same
    # working_dir path while the driver runs in it. The package is installed on both
    # nodes instead, as the cluster launcher's setup_commands do; real multi-machine
    # clusters use --working-dir as cluster/README.md shows.
    cmd = [
        c["ray"],
        "job",
        "submit",
        "--address",
        c["dashboard"],
        "--",
        # this interpreter (the venv's): the job's PATH need not point at it
        sys.executable,
        "-m",
        "plcql_ray.train",
        "--dataset",
        str(spread_dataset),
        "--num-learners",
        "2",
        "--num-cpus-per-learner",
        "2",
        "--num-updates",
        "20",
        "--updates-per-iteration",
        "10",
        "--batch-size",
        "64",
        "--eval-every",
        "0",
        "--eval-episodes",
        "2",
        "--eval-workers",
        "1",
        "--set",
        "ensemble_size=4",
        "--set",
        "critic_hidden=[32,32]",
        "--output",
        str(out),
        "--quiet",
    ]
    import time

    for _ in range(10):  # the head's job agent registers a few seconds after `ray start`
        r = subprocess.run(cmd, capture_output=True, text=True, env=c["env"], timeout=800)
        if "No available agent to submit job" not in r.stderr:
            break
        time.sleep(2)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    assert "succeeded" in (r.stdout + r.stderr)
    # logs are retrievable through the jobs API
    job_id = next(
        ln.split("'")[1]
        for ln in (r.stdout + r.stderr).splitlines()
        if "Job '" in ln and "submitted successfully" in ln
    )
    logs = subprocess.run(
        [c["ray"], "job", "logs", "--address", c["dashboard"], job_id],
        capture_output=True,
        text=True,
        env=c["env"],
        timeout=120,
    )
    assert "done: 20 updates" in logs.stdout
    res = json.loads((out / "result.json").read_text())
    assert res["ray"] == "cluster" and res["updates"] == 20 and res["num_learners"] == 2
    assert len(set(res["learner_nodes"])) == 2  # one learner on each node
    shutil.rmtree(out, ignore_errors=True)

    # a job the cluster cannot hold (3 learners x 2 CPUs + data > 5 CPUs) fails at once
    # with one line naming the resource and what fits, instead of waiting forever
    big = [a if a != "2" or cmd[i - 1] != "--num-learners" else "3" for i, a in enumerate(cmd)]
    import time as _t

    t0 = _t.time()
    r = subprocess.run(big, capture_output=True, text=True, env=c["env"], timeout=300)
    assert r.returncode != 0 and _t.time() - t0 < 120, (r.stdout + r.stderr)[-3000:]
    said = r.stdout + r.stderr
    assert (
        "resources: 3 learners x 2 CPU + 1 for the data tasks = 7 CPUs asked, the "
        "cluster has 5; fits: --num-learners 2" in said
    ), said[-3000:]
