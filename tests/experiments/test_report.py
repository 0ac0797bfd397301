"""The report from trial records alone (no Ray): a grid's finished and missing cells, its
scores against the records, and commands that name no path of the machine."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from plcql_ray.experiments.report import write_report
from plcql_ray.experiments.spec import GRID_FILE, load_experiment

ROOT = Path(__file__).parents[2]


def _grid(out: Path) -> list:
    """experiments/smoke.yaml's grid with its first cell finished (3 evaluations), its
    second missing, as the runner and Tune leave them on disk."""
    exp = load_experiment(ROOT / "experiments" / "smoke.yaml")
    out.mkdir()
    (out / GRID_FILE).write_text(
        json.dumps(
            {
                "name": exp.name,
                "file": "experiments/smoke.yaml",
                "protocol": exp.protocol.name,
                "protocol_describe": exp.protocol.describe,
                "machine": "test machine",
                "datasets": {},
                "cells": [c.to_dict() for c in exp.cells],
            }
        )
    )
    c = exp.cells[0]
    d = out / exp.name / f"{c.name}_00000"
    d.mkdir(parents=True)
    (d / "params.json").write_text(json.dumps({"cell": c.to_dict()}))
    every = c.trial["eval_every"]
    its = c.trial["num_updates"] // every
    rows = [
        {
            "training_iteration": i,
            "time_total_s": 36.0 * i,
            "eval": {"iteration": i, "score_mean": 10.0 * i, "return_mean": -50.0 + i},
            "learners": {"default_policy": {"num_updates": every * i, "par/expected_k": 1.5}},
            "experiment": {"iterations": its, "cpus": 1.0, "gpus": 0.0, "setup_s": 0.0},
        }
        for i in range(1, its + 1)
    ]
    (d / "result.json").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return [c, *exp.cells[1:]], rows


@pytest.mark.parametrize("relative", [True, False])
def test_report_of_a_partial_grid_names_no_machine_path(tmp_path, monkeypatch, relative):
    monkeypatch.chdir(tmp_path)
    cells, rows = _grid(tmp_path / "out")
    md = write_report("out" if relative else tmp_path / "out").read_text()
    # the directory as given or absolute: the commands name it relative to the working dir
    assert "--output out` then `python -m plcql_ray.experiments report out`" in md
    assert str(tmp_path) not in md
    with open(tmp_path / "out" / "results.csv") as fh:
        table = {r["variant"]: r for r in csv.DictReader(fh)}
    done, missing = table[cells[0].label], table[cells[1].label]
    last = cells[0].trial["last_evals"]
    want = np.mean([r["eval"]["score_mean"] for r in rows[-last:]])
    assert float(done["score_mean"]) == pytest.approx(want)
    assert done["status"] == "done" and done["seeds_done"] == "1"
    assert float(done["cpu_hours"]) == pytest.approx(36.0 * len(rows) / 3600)
    assert missing["status"] == "not run" and missing["seeds_done"] == "0"
    # one seed: its interval is the range (a point), and the table says so
    assert done["interval"] == "range"
    assert float(done["ci_low"]) == float(done["ci_high"]) == pytest.approx(want)
    assert f"range [{want:.1f}, {want:.1f}]" in md
    assert "with fewer the seeds' range [min, max]" in md


def test_confirming_seeds_get_rows_of_their_own(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cells, rows = _grid(tmp_path / "out")
    meta_file = tmp_path / "out" / GRID_FILE
    meta = json.loads(meta_file.read_text())
    meta["seed_roles"] = {"0": "confirm"}
    meta_file.write_text(json.dumps(meta))
    # exact values per state kind, as testbed trials report them
    res = next((tmp_path / "out").glob(f"*/{cells[0].name}_*/result.json"))
    for r in rows:
        r["eval"]["per_kind"] = {"covered": 0.9, "sparse": 0.2, "mean": 0.55}
        r["learners"]["default_policy"].update(
            {"par/expected_k_covered": 2.8, "par/expected_k_sparse": 1.0}
        )
    res.write_text("".join(json.dumps(r) + "\n" for r in rows))
    md = write_report("out").read_text()
    assert (
        f"| {cells[0].task} | {cells[0].label} | 1 confirm | 0.900 range [0.900, 0.900] | 2.80 |"
    ) in md
    with open(tmp_path / "out" / "results.csv") as fh:
        table = {r["variant"]: r for r in csv.DictReader(fh)}
    assert table[cells[0].label]["seed_role"] == "confirm"
    assert f"| {cells[0].label} | 1/1 confirm |" in md
    assert "seeds 0 are fresh and confirm them" in md
    assert "a chosen setting's figure is its confirm row" in md
