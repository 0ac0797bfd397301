"""The behaviour policies shipped in the package: complete, and at the OMAR quality levels."""

from __future__ import annotations

import numpy as np
import pytest

from plcql_ray.behaviour.rollout import rollout_returns
from plcql_ray.behaviour.store import PACKAGE_DIR, has_bundle, load_bundle, reference_returns
from plcql_ray.envs import get_task

TASKS = [
    "mpe/spread",
    "mpe/spread-discrete",
    "mpe/tag",
    "mpe/world",
    "mpe/tag-omar",
    "mpe/world-omar",
    "mamujoco/halfcheetah-2x3",
    "mamujoco/halfcheetah-6x1",
]


@pytest.mark.parametrize("task_id", TASKS)
def test_bundle_ships_and_orders_the_qualities(task_id):
    assert has_bundle(task_id, PACKAGE_DIR), f"no shipped behaviour policies for {task_id}"
    m = load_bundle(task_id, PACKAGE_DIR).meta
    ref = m["reference_returns"]
    assert ref["expert"] > m["medium"]["return"] > ref["random"]
    assert 30 <= m["medium"]["normalised"] <= 70
    assert ref["expert_episodes"] >= 100 and ref["random_episodes"] >= 100
    sched = m["medium_replay"]["schedule"]
    assert sched[0]["policy"] == "random" and sum(x["steps"] for x in sched) == m["medium"]["step"]
    # every card carries the same references (the registry's own random return, where it
    # has one, agrees with the bundle's)
    spec_ref = reference_returns(get_task(task_id))
    assert spec_ref["expert"] == pytest.approx(ref["expert"])
    assert spec_ref["random"] == pytest.approx(ref["random"], abs=1e-3)


@pytest.mark.parametrize("task_id", ["mpe/spread", "mpe/tag"])
def test_shipped_expert_reproduces_its_reference(task_id):
    """20 fresh episodes of the shipped expert land near the recorded 100-episode mean."""
    task = get_task(task_id)
    b = load_bundle(task_id, PACKAGE_DIR)
    r = rollout_returns(task, b.policy("expert", task), 20, seed=123)
    ref = b.meta["reference_returns"]
    assert abs(r.mean() - ref["expert"]) < 4 * r.std() / np.sqrt(20) + 1.0
    assert r.mean() > ref["random"]
