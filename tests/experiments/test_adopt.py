"""``run --adopt``: a grid that goes on in another output (another machine, a later
session) from the trials.jsonl a report recorded, end to end on the PAR testbed (Tune
trials of the core learner, seconds each): the adopted trial is not run again, its
numbers are the first report's, and a record made on other data is refused before
anything is written."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from plcql_ray.experiments.report import TRIALS_FILE, read_records

ROOT = Path(__file__).parents[2]
pytestmark = [pytest.mark.ray, pytest.mark.timeout(1800)]

SPEC = """\
name: adopt_testbed
protocol: testbed
seeds: [0, 1]
training: {ensemble_size: 2, alpha: 0.0}
trial: {batch_size: 64, num_updates: 300, eval_every: 100}
tasks:
  - {task: toy/par-coverage, quality: coverage}
variants:
  fixed-k1: {variant: fixed-k, k: 1}
"""


def _run(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1"}
    env.pop("RAY_ADDRESS", None)
    return subprocess.run(
        [sys.executable, "-m", "plcql_ray.experiments", "run", str(tmp_path / "adopt.yaml"), *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=1200,
    )


def test_a_grid_goes_on_in_another_output_from_the_recorded_trials(tmp_path):
    (tmp_path / "adopt.yaml").write_text(SPEC)
    first = _run(tmp_path, "--output", "first", "--only", "seed=0")
    assert first.returncode == 0, first.stderr[-3000:]
    recorded = read_records(tmp_path / "first" / TRIALS_FILE)
    assert [r.cell.seed for r in recorded] == [0] and recorded[0].finished

    dry = _run(tmp_path, "--dry-run", "--adopt", f"first/{TRIALS_FILE}")  # what would run
    assert dry.returncode == 0 and "1 finished trials kept; 1 to run" in dry.stdout
    assert "fixed-k1-s1:" in dry.stdout and "fixed-k1-s0:" not in dry.stdout

    second = _run(tmp_path, "--output", "second", "--adopt", f"first/{TRIALS_FILE}")
    assert second.returncode == 0, second.stderr[-3000:]
    assert "1 finished trials of the selected cells adopted" in second.stdout
    meta = json.loads((tmp_path / "second" / "experiment.json").read_text())
    adopted, ran = meta["parts"]
    assert adopted["adopted_from"] == f"first/{TRIALS_FILE}" and len(adopted["cells"]) == 1
    assert ran["cells"] == ["toy-par-coverage-coverage-fixed-k1-s1"]  # only seed 1 ran
    assert not list((tmp_path / "second").glob("*/*-s0_*"))  # no trial folder for seed 0
    both = {r.cell.seed: r for r in read_records(tmp_path / "second" / TRIALS_FILE)}
    assert sorted(both) == [0, 1]
    assert both[0].evals == recorded[0].evals  # the adopted numbers, unchanged
    md = (tmp_path / "second" / "results.md").read_text()
    assert f"run {tmp_path / 'adopt.yaml'} --output second --adopt first/{TRIALS_FILE}`" in md
    assert "| 2/2 |" in md

    # a record made on other data: refused before any output is written
    line = json.loads((tmp_path / "first" / TRIALS_FILE).read_text())
    line["dataset_sha256"] = "0" * 64
    (tmp_path / "other.jsonl").write_text(json.dumps(line) + "\n")
    third = _run(tmp_path, "--output", "third", "--adopt", "other.jsonl")
    assert third.returncode == 2
    assert "trained on data whose decoded values have SHA-256 " + "0" * 64 in third.stderr
    assert not (tmp_path / "third" / "experiment.json").exists()
    assert not list((tmp_path / "third").glob("*"))
