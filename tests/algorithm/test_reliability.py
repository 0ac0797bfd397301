"""Faults and bad state: non-finite values stop the run, SIGTERM checkpoints and stops,
damaged checkpoints are skipped, a resume into another run's directory is refused, and a
job the cluster cannot hold fails at once with the flags that fit."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from plcql_ray import runstate
from plcql_ray.core.buffer import MetricSums
from plcql_ray.core.config import ConfigError

ROOT = Path(__file__).parents[2]

SMALL = [
    "--set",
    "critic_hidden=[16,16]",
    "--set",
    "actor_hidden=[16]",
    "--set",
    "par_hidden=[16]",
    "--set",
    "ensemble_size=2",
    "--batch-size",
    "64",
    "--set",
    "compile=false",
    "--set",
    "penalty_precision=float32",
    "--eval-episodes",
    "2",
    "--eval-workers",
    "1",
    "--updates-per-iteration",
    "10",
    "--quiet",
]


def _env():
    env = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1", "TQDM_DISABLE": "1"}
    env.pop("RAY_ADDRESS", None)
    return env


def _train(*args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "plcql_ray.train", *args, *SMALL],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=_env(),
    )


# ---- unit level ---------------------------------------------------------------------------
def test_metric_sums_name_the_first_bad_update_and_quantity():
    from plcql_ray.core.batch import random_batch
    from plcql_ray.core.config import CoreConfig
    from plcql_ray.core.results import NonFiniteError
    from plcql_ray.core.spec import AgentSpec
    from plcql_ray.core.update import PLCQLUpdater

    spec = AgentSpec.continuous(2, 8, 4, 2, low=0.0, high=1.0)
    up = PLCQLUpdater(
        CoreConfig(critic_hidden=(8,), actor_hidden=(8,), par_hidden=(8,), ensemble_size=2), spec
    )
    sums = MetricSums()
    b = random_batch(spec, 16)
    for i in range(4):
        if i == 2:  # a reward that overflows: the TD loss of update 3 is infinite
            b = dataclasses.replace(b, reward=torch.full_like(b.reward, 3e38))
        sums.add(up.update(b))
    sums.means()
    with pytest.raises(NonFiniteError, match=r"losses/critic_td.* at update 3") as e:
        sums.check_finite()
    assert e.value.update == 3


def test_resource_check_names_what_was_asked_and_what_fits():
    two_small = [{"CPU": 1.0}, {"CPU": 1.0}]
    s = {"num_learners": 2, "num_cpus_per_learner": 1, "num_gpus_per_learner": 0}
    with pytest.raises(
        ConfigError,
        match=r"3 CPUs asked, the cluster has 2; fits: "
        r"--num-learners 1",
    ):
        runstate.check_resources(s, two_small)
    runstate.check_resources({**s, "num_learners": 1}, two_small)
    runstate.check_resources({**s, "num_learners": 0}, two_small)  # learns in the driver
    with pytest.raises(ConfigError, match=r"2 GPUs asked, the cluster has none"):
        runstate.check_resources({**s, "num_gpus_per_learner": 1}, [{"CPU": 8.0}])
    with pytest.raises(
        ConfigError,
        match=r"asks for 4 CPUs on one node, the largest node "
        r"has 2",
    ):
        runstate.check_resources(
            {**s, "num_learners": 1, "num_cpus_per_learner": 4},
            [{"CPU": 2.0}, {"CPU": 2.0}, {"CPU": 2.0}],
        )


def test_a_truncated_last_metrics_line_is_dropped_and_others_are_errors(tmp_path):
    f = tmp_path / "metrics.jsonl"
    f.write_text('{"num_updates": 10}\n{"num_updates": 20}\n{"num_upd')  # killed mid-write
    assert runstate.read_metrics(f) == [{"num_updates": 10}, {"num_updates": 20}]
    f.write_text('{"num_updates": 10}\n{"num_upd\n{"num_updates": 30}\n')
    with pytest.raises(ConfigError, match=r"metrics.jsonl:2: not a JSON line"):
        runstate.read_metrics(f)
    assert runstate.read_metrics(tmp_path / "none.jsonl") == []


def test_checkpoint_checksums_catch_truncation_and_fall_back(tmp_path):
    class FakeAlgo:
        def __init__(self, payload):
            self.payload = payload

        def save_to_path(self, p):
            Path(p).mkdir(parents=True)
            (Path(p) / "state.bin").write_bytes(self.payload)

    for u in (10, 20, 30):
        runstate.save_checkpoint(FakeAlgo(bytes([u]) * 1000), tmp_path, u)
    assert runstate.latest_intact(tmp_path)[1] == 30
    newest = tmp_path / "checkpoints" / "update_00000030" / "state.bin"
    newest.write_bytes(newest.read_bytes()[:10])  # truncated
    warnings = []
    ck, u = runstate.latest_intact(tmp_path, warn=warnings.append)
    assert u == 20 and "update_00000030" in warnings[0] and "checksum mismatch" in warnings[0]
    for d in (tmp_path / "checkpoints").iterdir():
        (d / "state.bin").write_bytes(b"x")
    with pytest.raises(runstate.CheckpointError, match="no intact checkpoint"):
        runstate.latest_intact(tmp_path)

    class Failing(FakeAlgo):
        def save_to_path(self, p):
            super().save_to_path(p)
            raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        runstate.save_checkpoint(Failing(b"y"), tmp_path, 40)
    assert not any(p.name.endswith("40") for p in (tmp_path / "checkpoints").iterdir())


# ---- the train job ----------------------------------------------------------------------


@pytest.mark.ray
@pytest.mark.timeout(600)
def test_non_finite_loss_stops_with_one_line_and_no_checkpoint(spread_dataset, tmp_path):
    out = tmp_path / "nf"
    r = _train(
        "--dataset",
        str(spread_dataset),
        "--num-updates",
        "20",
        "--checkpoint-every",
        "10",
        "--set",
        "reward_scale=1e39",
        "--output",
        str(out),
    )
    assert r.returncode == 3, r.stderr[-2000:]
    line = r.stderr.strip().splitlines()[-1]
    assert "non-finite losses/critic_td" in line and "at update 1" in line
    assert "last good checkpoint: none" in line
    assert not (out / "checkpoints").exists() or not any((out / "checkpoints").iterdir())


@pytest.mark.slow  # fault injection end to end: make test-all
@pytest.mark.ray
@pytest.mark.timeout(900)
def test_sigterm_checkpoints_and_resume_refuses_another_run(spread_dataset, tmp_path):
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "plcql_ray.train",
        "--dataset",
        str(spread_dataset),
        "--num-updates",
        "5000",
        "--checkpoint-every",
        "5000",
        "--eval-every",
        "0",
        "--output",
        str(out),
        *SMALL,
    ]
    p = subprocess.Popen(
        cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    metrics = out / "metrics.jsonl"
    t0 = time.time()
    while time.time() - t0 < 300 and not (
        metrics.exists() and metrics.read_text().count("\n") >= 2
    ):
        time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "stopped at update" in err and "--resume" in err
    stopped = int(err.split("stopped at update ")[1].split(":")[0])
    assert stopped % 10 == 0 and 0 < stopped < 5000
    assert (out / "checkpoints" / f"update_{stopped:08d}" / ".complete").exists()
    rows = [json.loads(x) for x in metrics.read_text().splitlines()]
    assert rows[-1]["num_updates"] == stopped

    # a different algorithm setting may not continue this run's checkpoint
    r = _train(
        "--dataset",
        str(spread_dataset),
        "--num-updates",
        str(stopped + 10),
        "--output",
        str(out),
        "--resume",
        "--set",
        "alpha=2.5",
    )
    assert r.returncode == 2 and "training.alpha was 1.0, now 2.5" in r.stderr
    # a new budget may, and is recorded
    r = _train(
        "--dataset",
        str(spread_dataset),
        "--num-updates",
        str(stopped + 10),
        "--eval-every",
        "0",
        "--checkpoint-every",
        "10",
        "--output",
        str(out),
        "--resume",
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"at update {stopped}" in r.stdout
    rows = [json.loads(x) for x in metrics.read_text().splitlines()]
    assert [x["num_updates"] for x in rows] == list(range(10, stopped + 20, 10))
    ident = json.loads((out / "run.json").read_text())
    assert any("num_updates: 5000" in c for c in ident["resumes"][-1])


def _learner_pids() -> set[int]:
    # RLlib runs remote learners in its "_WrappedExecutable" actors
    r = subprocess.run(["pgrep", "-f", "ray::_WrappedExecutable"], capture_output=True, text=True)
    return {int(x) for x in r.stdout.split()}


def _final_params(out: Path) -> dict:
    """The final checkpoint's module parameters (msgpack), flattened to name -> array."""
    return runstate.module_state(sorted((out / "checkpoints").glob("update_*"))[-1])


def _same_run(out: Path, ref: Path) -> None:
    """Every iteration once, the same losses, the same final evaluation and parameters
    as the uninterrupted reference run."""
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    ref_rows = [json.loads(x) for x in (ref / "metrics.jsonl").read_text().splitlines()]
    assert [x["num_updates"] for x in rows] == list(range(10, 210, 10))  # none twice or lost
    for a, b in zip(rows, ref_rows):
        for k in ("losses/critic_td", "losses/penalty", "q/mean", "par/expected_k"):
            assert a[k] == b[k], (a["num_updates"], k)
    res, ref_res = (json.loads((d / "result.json").read_text()) for d in (out, ref))
    assert res["updates"] == 200 and res["return_mean"] == ref_res["return_mean"]
    got, want = _final_params(out), _final_params(ref)
    assert got.keys() == want.keys() and len(got) > 4
    for k in want:  # bit for bit
        assert np.array_equal(np.asarray(got[k]), np.asarray(want[k])), k


COMMON = [
    "--num-updates",
    "200",
    "--num-learners",
    "1",
    "--checkpoint-every",
    "30",
    "--eval-every",
    "200",
]


@pytest.fixture(scope="module")
def reference_run(spread_dataset, tmp_path_factory):
    """The uninterrupted run the faulty ones must end identical to."""
    ref = tmp_path_factory.mktemp("ref") / "run"
    r = _train("--dataset", str(spread_dataset), *COMMON, "--output", str(ref))
    assert r.returncode == 0, r.stderr[-2000:]
    return ref


def _start(spread_dataset, out: Path, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "plcql_ray.train",
            "--dataset",
            str(spread_dataset),
            *COMMON,
            "--output",
            str(out),
            *SMALL,
        ],
        cwd=ROOT,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def _wait_rows(out: Path, n: int, timeout: float = 300) -> None:
    metrics = out / "metrics.jsonl"
    t0 = time.time()
    while time.time() - t0 < timeout and not (
        metrics.exists() and metrics.read_text().count("\n") >= n
    ):
        time.sleep(0.2)


@pytest.mark.slow  # fault injection end to end: make test-all
@pytest.mark.ray
@pytest.mark.timeout(900)
def test_a_killed_learner_is_restarted_from_the_checkpoint_and_ends_identical(
    spread_dataset, reference_run, tmp_path
):
    out = tmp_path / "faulty"
    before = _learner_pids()
    p = _start(spread_dataset, out)
    _wait_rows(out, 4)  # past the first checkpoint (30)
    pids = _learner_pids() - before
    assert pids, "no learner process found"
    for pid in pids:
        os.kill(pid, signal.SIGKILL)  # the learner dies mid-run
    _, err = p.communicate(timeout=600)
    assert p.returncode == 0, err[-3000:]
    assert "learner failure" in err and "restarted at update" in err
    _same_run(out, reference_run)


@pytest.mark.slow  # fault injection end to end: make test-all
@pytest.mark.ray
@pytest.mark.timeout(900)
def test_a_killed_driver_resumes_to_the_same_final_state(spread_dataset, reference_run, tmp_path):
    from tests.conftest import cmdline_matches, in_session, kill_processes

    out = tmp_path / "killed"
    p = _start(spread_dataset, out, start_new_session=True)
    _wait_rows(out, 7)  # past the checkpoint at 60, before the next at 90
    os.killpg(p.pid, signal.SIGKILL)  # the driver and its process group, no warning
    p.communicate(timeout=60)
    # its local Ray instance's daemons (in its session, or named by its session dir)
    kill_processes(in_session(p.pid))
    kill_processes(cmdline_matches(rf"session_[0-9_-]+_{p.pid}\b"))
    assert not (out / "result.json").exists()
    done = runstate.latest_intact(out)[1]
    assert 30 <= done < 200
    r = _train("--dataset", str(spread_dataset), *COMMON, "--output", str(out), "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"at update {done}" in r.stdout
    _same_run(out, reference_run)
