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
pytestmark = [pytest.mark.ray, pytest.mark.timeout(900)]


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
        "name": "resume", "defaults": str(ROOT / "tune_configs" / "defaults.yaml"),
        "num_samples": 3, "max_concurrent_trials": 1, "seed": 1,
        "scheduler": {"type": "none"},
        "trial": {"num_updates": 20, "updates_per_iteration": 10, "batch_size": 64,
                  "eval_episodes": 2, "eval_workers": 1},
        "training": {"critic_hidden": [16, 16], "actor_hidden": [16], "par_hidden": [16],
                     "compile": False, "penalty_precision": "float32"},
        "search": {"temperature": {"type": "loguniform", "low": 0.1, "high": 10.0},
                   "ensemble_size": {"type": "choice", "values": [2, 4]}},
        "tasks": [{"task": "mpe/spread", "quality": "random",
                   "dataset": str(spread_dataset)}],
    }
    f = tmp_path / "sweep.yaml"
    f.write_text(yaml.safe_dump(sweep))
    out = tmp_path / "out"
    env = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1"}
    env.pop("RAY_ADDRESS", None)
    cmd = [sys.executable, "-m", "plcql_ray.tune", str(f), "--output", str(out)]
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)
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

    r = subprocess.run([*cmd, "--resume"], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=600)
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
