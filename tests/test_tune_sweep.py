"""A real sweep: killed mid-way, resumed, finished trials are not rerun."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from tests.conftest import cmdline_matches, in_session, kill_processes

ROOT = Path(__file__).parents[1]
pytestmark = [pytest.mark.ray, pytest.mark.timeout(1800)]


def _finished_trials(exp: Path, iters: int) -> dict[str, int]:
    out = {}
    for d in exp.glob("plcql_*"):
        f = d / "result.json"
        if f.exists():
            its = [json.loads(x)["training_iteration"] for x in f.read_text().splitlines() if x]
            if its and max(its) >= iters:
                out[d.name] = len(its)
    return out


@pytest.mark.slow  # fault injection end to end: make test-all
def test_sweep_resume_after_killed_driver(tmp_path, spread_dataset):
    sweep = {
        "name": "resume",
        "defaults": str(ROOT / "tune_configs" / "defaults.yaml"),
        "num_samples": 3,
        "max_concurrent_trials": 1,
        "seed": 1,
        "scheduler": {"type": "none"},
        "trial": {
            "num_updates": 20,
            "updates_per_iteration": 10,
            "batch_size": 64,
            "eval_episodes": 2,
            "eval_workers": 1,
        },
        "training": {
            "critic_hidden": [16, 16],
            "actor_hidden": [16],
            "par_hidden": [16],
            "compile": False,
            "penalty_precision": "float32",
        },
        "search": {
            "temperature": {"type": "loguniform", "low": 0.1, "high": 10.0},
            "ensemble_size": {"type": "choice", "values": [2, 4]},
        },
        "tasks": [{"task": "mpe/spread", "quality": "random", "dataset": str(spread_dataset)}],
    }
    f = tmp_path / "sweep.yaml"
    f.write_text(yaml.safe_dump(sweep))
    out = tmp_path / "out"
    env = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1"}
    env.pop("RAY_ADDRESS", None)
    cmd = [sys.executable, "-m", "plcql_ray.tune", str(f), "--output", str(out)]
    p = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    exp = out / "mpe-spread-random"
    t0 = time.time()
    while time.time() - t0 < 400 and not _finished_trials(exp, 2):
        time.sleep(1)
    before = _finished_trials(exp, 2)
    os.killpg(p.pid, signal.SIGKILL)  # the driver and everything it started
    p.wait()
    assert before, "no trial finished before the kill"
    assert not (out / "results.csv").exists()
    # what is left of the killed driver's local Ray instance: its daemons, by session and
    # by session directory (named after the driver's pid); never `ray stop`, which would
    # stop every Ray instance on this machine, a user's training run included
    kill_processes(in_session(p.pid))
    kill_processes(cmdline_matches(rf"session_[0-9_-]+_{p.pid}\b"))

    r = subprocess.run(
        [*cmd, "--resume"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming the interrupted search" in r.stdout
    after = _finished_trials(exp, 2)
    assert len(after) == 3
    for name, n in before.items():  # finished trials were not run again
        assert after[name] == n == 2, name
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 3
    assert (out / "best_mpe-spread-random.yaml").exists()
    assert (exp / "optuna_history.png").exists()


def test_sweep_on_object_storage_writes_only_to_the_bucket(s3, tmp_path, spread_dataset):
    """A sweep with ``--output s3://...`` (moto's S3 server): Tune's trials, the tables,
    the best config and Optuna's plots land in the bucket, nothing under the working
    directory; ``--resume`` from the bucket alone (staging copy deleted) finds the task
    finished and reruns nothing."""
    import shutil

    from tests.conftest import s3_keys

    sweep = {
        "name": "s3sweep",
        "defaults": str(ROOT / "tune_configs" / "defaults.yaml"),
        "num_samples": 2,
        "max_concurrent_trials": 1,
        "seed": 0,
        "scheduler": {"type": "none"},
        "trial": {
            "num_updates": 20,
            "updates_per_iteration": 10,
            "batch_size": 64,
            "eval_episodes": 2,
            "eval_workers": 1,
        },
        "training": {
            "critic_hidden": [16, 16],
            "actor_hidden": [16],
            "par_hidden": [16],
            "compile": False,
            "penalty_precision": "float32",
        },
        "search": {"temperature": {"type": "loguniform", "low": 0.1, "high": 10.0}},
        "tasks": [{"task": "mpe/spread", "quality": "random", "dataset": str(spread_dataset)}],
    }
    f = tmp_path / "sweep.yaml"
    f.write_text(yaml.safe_dump(sweep))
    work = tmp_path / "work"
    work.mkdir()
    env = {
        **os.environ,
        "RAY_DATA_DISABLE_PROGRESS_BARS": "1",
        "PLCQL_RAY_CACHE": str(tmp_path / "cache"),
    }
    env.pop("RAY_ADDRESS", None)
    from mlflow.tracking import MlflowClient

    from tests.tracked import mlflow_runs

    ml_uri = f"sqlite:///{tmp_path / 'mlflow.db'}"  # tracked in MLflow: a SQLite store
    MlflowClient(ml_uri).create_experiment(
        "sweeps", artifact_location=(tmp_path / "mlruns").as_uri()
    )
    uri = "s3://plcql/sweeps/s3sweep"
    cmd = [
        sys.executable,
        "-m",
        "plcql_ray.tune",
        str(f),
        "--output",
        uri,
        "--track",
        "mlflow",
        "--track-uri",
        ml_uri,
        "--track-project",
        "sweeps",
    ]
    r = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert f"outputs: {uri}" in r.stdout and f"results: {uri}/results.csv" in r.stdout
    keys = s3_keys(s3, "sweeps/s3sweep/")
    for k in (
        "results.csv",
        "results.md",
        "sweep_rows.json",
        "best_mpe-spread-random.yaml",
        "mpe-spread-random/optuna_history.png",
        "mpe-spread-random/SWEEP_TASK_DONE",
    ):
        assert k in keys, (k, keys)
    trials = {k.split("/")[1] for k in keys if k.startswith("mpe-spread-random/plcql_")}
    assert len(trials) == 2
    assert all(
        any(k.startswith(f"mpe-spread-random/{t}/checkpoint_") for k in keys) for t in trials
    )
    body = s3.get_object(Bucket="plcql", Key="sweeps/s3sweep/results.csv")["Body"].read()
    assert len(body.decode().splitlines()) == 1 + 2
    assert list(work.iterdir()) == []
    # one MLflow run per trial (the searched temperature a parameter, the evaluations
    # metrics, the trial's files artifacts) and one holding the sweep's tables
    runs = {r["name"]: r for r in mlflow_runs(ml_uri, "sweeps")}
    assert set(runs) == {*trials, "s3sweep-results"}
    temps = sorted(float(runs[t]["params"]["temperature"]) for t in trials)
    assert len(set(temps)) == 2 and all(0.1 <= x <= 10.0 for x in temps)
    for t in trials:
        assert runs[t]["status"] == "FINISHED"
        assert sorted(runs[t]["metrics"]["eval/score_mean"]) == [1, 2]
        assert "result.json" in runs[t]["artifacts"]
    assert {"results.csv", "results.md", "best_mpe-spread-random.yaml"} <= set(
        runs["s3sweep-results"]["artifacts"]
    )

    shutil.rmtree(tmp_path / "cache" / "staging")
    r = subprocess.run(
        [*cmd, "--resume"], cwd=work, env=env, capture_output=True, text=True, timeout=1200
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "finished earlier; skipped" in r.stdout
    assert {
        k.split("/")[1]
        for k in s3_keys(s3, "sweeps/s3sweep/")
        if k.startswith("mpe-spread-random/plcql_")
    } == trials
    assert list(work.iterdir()) == []
