"""The one episode loop: padding, legal masks, fixed opponents, end-of-episode rule."""

from __future__ import annotations

import numpy as np
import pytest

from plcql_ray.behaviour.store import has_bundle, load_bundle, shipped_opponent
from plcql_ray.envs import get_task
from plcql_ray.envs.rollout import TaskEnv, episode_end, episode_returns, run_episode


class _Env:
    def __init__(self, agents):
        self.agents = agents


@pytest.mark.parametrize(
    "term,trunc,alive,want",
    [
        ({"a": True, "b": True}, {"a": False, "b": False}, ["a"], (True, False)),
        ({"a": True, "b": False}, {"a": False, "b": False}, ["a"], (False, False)),
        ({"a": False, "b": False}, {"a": False, "b": True}, ["a"], (False, True)),
        ({"a": True, "b": True}, {"a": True, "b": True}, [], (True, False)),  # terminal wins
        ({"a": False, "b": False}, {"a": False, "b": False}, [], (False, True)),  # env emptied
    ],
)
def test_episode_end_rule(term, trunc, alive, want):
    assert episode_end(term, trunc, ("a", "b"), _Env(alive)) == want


def test_mpe_episode_is_25_steps_truncated_with_padded_obs():
    task = get_task("mpe/world")  # heterogeneous obs/actions, fixed good agents
    if not has_bundle("mpe/world"):
        pytest.skip("no shipped mpe/world bundle")
    tenv = TaskEnv(task, opponent=shipped_opponent(task))
    rng = np.random.default_rng(0)
    low, high = task.spec.padded_bounds()
    ep = run_episode(tenv, lambda o, legal, r: r.uniform(low, high).astype(np.float32), rng, seed=0)
    assert len(ep["reward"]) == 25 and ep["truncated"][-1] and not ep["terminated"].any()
    assert ep["obs"].shape == (25, 4, max(task.spec.obs_sizes))
    assert ep["state"].shape == (25, task.spec.state_size)
    np.testing.assert_array_equal(ep["next_obs"][:-1], ep["obs"][1:])
    # the reward of a step is the team reward of its agent rewards
    np.testing.assert_allclose(ep["reward"], ep["agent_rewards"].sum(1), rtol=1e-6)
    tenv.close()


def test_discrete_episode_records_legal_masks():
    task = get_task("mpe/spread-discrete")
    tenv = TaskEnv(task)
    ep = run_episode(
        tenv,
        lambda o, legal, r: np.array([r.choice(np.flatnonzero(x)) for x in legal]),
        np.random.default_rng(1),
    )
    assert ep["legal_actions"].shape == (25, 3, 5) and ep["legal_actions"].all()
    assert ep["next_legal_actions"].shape == (25, 3, 5)


def test_fixed_agents_need_an_explicit_opponent():
    task = get_task("mpe/tag")
    tenv = TaskEnv(task)  # no opponent given: the task holds none of its own
    tenv.reset(seed=0)
    with pytest.raises(ValueError, match="give TaskEnv an opponent policy"):
        tenv.step(np.full((3, 5), 0.5, np.float32))
    if has_bundle("mpe/tag"):
        opp = shipped_opponent(task)
        assert opp is shipped_opponent(task)  # loaded once
        a = opp.mean_action(TaskEnv(task, opponent=opp).opponents.pad_obs(tenv.obs))
        assert a.shape[0] == 1 and (a >= 0).all() and (a <= 1).all()


def test_returns_are_seeded_and_record_free():
    task = get_task("mpe/spread")
    b = load_bundle("mpe/spread")
    pol = b.policy("expert", task)
    tenv = TaskEnv(task)
    r1 = episode_returns(tenv, pol.act, 3, seed=5)
    r2 = episode_returns(tenv, pol.act, 3, seed=5)
    np.testing.assert_array_equal(r1, r2)
    rec = run_episode(tenv, pol.act, np.random.default_rng(5), seed=5)
    assert float(rec["reward"].sum()) == pytest.approx(r1[0], rel=1e-6)
