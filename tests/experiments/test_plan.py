"""``run FILE --plan``: each trial's cost from a few updates and episodes measured here."""

from __future__ import annotations

from pathlib import Path

import pytest

from plcql_ray.experiments import plan as P
from plcql_ray.experiments.spec import load_experiment, select_cells

ROOT = Path(__file__).parents[2]


def test_plan_measures_each_learner_once_and_adds_up(monkeypatch):
    exp = load_experiment(ROOT / "experiments" / "smoke.yaml")
    exp = exp.__class__(
        **{
            **exp.__dict__,
            "seeds": [0, 1],
            "cells": exp.cells
            + [c.__class__(c.task, c.quality, c.label, 1, c.training, c.trial) for c in exp.cells],
        }
    )
    import plcql_ray.bench as bench

    calls = []
    real = bench.time_update

    def counted(*a, **k):
        calls.append(a[0].variant)
        return real(*a, **k)

    monkeypatch.setattr(bench, "time_update", counted)
    costs = P.plan(exp, iters=2)
    assert sorted(calls) == ["cfcql", "plcql"]  # two learners, two seeds: two measurements
    assert len(costs) == 4
    for tc in costs:
        t = tc.cell.trial
        want = (
            t["num_updates"] * tc.s_per_update
            + t["num_updates"] // t["eval_every"] * t["eval_episodes"] * tc.s_per_episode
        )
        assert tc.hours == pytest.approx(want / 3600) and tc.s_per_update > 0
    text = P.format_plan(exp, costs, 2, "cpu", "this machine")
    total = sum(tc.hours for tc in costs)
    assert f"total {total:.1f} CPU-h" in text and all(tc.cell.name in text for tc in costs)


def test_a_protocol_override_changes_the_budget():
    small = load_experiment(ROOT / "experiments" / "paper" / "table2_mpe.yaml")
    paper = load_experiment(ROOT / "experiments" / "paper" / "table2_mpe.yaml", "paper")
    assert {c.trial["num_updates"] for c in small.cells} == {1_500}
    world = select_cells(paper, "task=mpe/world-omar")
    assert {c.trial["num_updates"] for c in world.cells} == {25_000}
    assert {c.trial["dataset_scale"] for c in paper.cells} == {"paper"}
