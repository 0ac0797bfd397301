"""NumPy behaviour policies against the torch actors they were exported from."""

from __future__ import annotations

import numpy as np
import torch

from plcql_ray.behaviour.policy import TeamPolicy
from plcql_ray.behaviour.settings import settings_for
from plcql_ray.behaviour.trainer import Team, TeamLearner, TrainSettings
from plcql_ray.envs import get_task


def _learner(task_id, seed=0, **settings):
    task = get_task(task_id)
    env = task.make_env()
    env.reset(seed=0)
    team = Team.from_env(env, task.spec.agent_ids, task.spec.state_size)
    return (
        task,
        team,
        TeamLearner(team, TrainSettings(**settings), 10, torch.Generator().manual_seed(seed)),
    )


def test_numpy_forward_matches_torch_continuous():
    task, team, lrn = _learner("mpe/world")  # heterogeneous: leader has 9 action dims
    pol = lrn.policy()
    obs = np.random.default_rng(0).normal(size=(4, 34)).astype(np.float32)
    with torch.no_grad():
        ref = lrn.actors(torch.from_numpy(obs)[None])[0][0].numpy()
    np.testing.assert_allclose(pol.mean_action(obs), ref, rtol=1e-5, atol=1e-6)
    assert not pol.mean_action(obs)[1:, 5:].any()  # padding of the 5-dim agents


def test_shared_td3_actor_ships_as_the_same_per_agent_function():
    # many-agent spread trains one actor with an agent-id input; the bundle's per-agent
    # NumPy weights must compute the same actions for every agent
    task, team, lrn = _learner("mpe/spread-n6", share_actor=True)
    assert settings_for("mpe/spread-n6").share_actor and not settings_for("mpe/spread").share_actor
    # random weights from a seeded generator (the global one's state depends on which tests
    # ran before), small enough that the outputs do not saturate at the action bounds
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in lrn.actors.parameters():
            p.normal_(0, 0.2, generator=g)
    obs = np.random.default_rng(0).normal(size=(6, task.spec.obs_sizes[0])).astype(np.float32)
    with torch.no_grad():
        ref = lrn.actors(torch.from_numpy(obs)[None])[0][0].numpy()
    pol = lrn.policy()
    assert pol.n_agents == 6
    np.testing.assert_allclose(pol.mean_action(obs), ref, rtol=1e-5, atol=1e-5)
    # agents differ only through the id input: the same observation, different actions
    same = np.repeat(obs[:1], 6, axis=0)
    assert np.ptp(pol.mean_action(same), axis=0).max() > 1e-3


def test_exploration_stays_in_bounds_and_has_the_set_scale():
    task, team, lrn = _learner("mamujoco/halfcheetah-2x3")
    pol = lrn.policy()
    rng = np.random.default_rng(1)
    obs = np.zeros((2, 12), np.float32)
    a = np.stack([pol.act(obs, None, rng) for _ in range(4000)])
    assert a.min() >= -1.0 and a.max() <= 1.0
    mean = pol.mean_action(obs)
    inside = np.abs(mean) < 0.5
    # noise 0.1 x half range (1.0): std 0.1 where clipping does not bite
    np.testing.assert_allclose((a - mean).std(axis=0)[inside], 0.1, rtol=0.1)


def test_discrete_sampling_follows_softmax_and_legal_mask():
    w = [np.zeros((1, 3, 4), np.float32)]
    b = [np.array([[[0.0, 1.0, 2.0, 5.0]]], np.float32)]
    valid = np.array([[True, True, True, False]])  # action 3 does not exist for this agent
    pol = TeamPolicy("discrete", w, b, valid=valid)
    rng = np.random.default_rng(0)
    obs = np.zeros((1, 3), np.float32)
    draws = np.array([pol.act(obs, None, rng)[0] for _ in range(20000)])
    p = np.exp([0.0, 1.0, 2.0])
    p /= p.sum()
    np.testing.assert_allclose(np.bincount(draws, minlength=4)[:3] / len(draws), p, atol=0.015)
    assert (draws != 3).all()
    legal = np.array([[1, 1, 0, 1]], np.uint8)
    draws = np.array([pol.act(obs, legal, rng)[0] for _ in range(2000)])
    assert set(np.unique(draws)) == {0, 1}
    assert pol.mean_action(obs, legal)[0] == 1


def test_arrays_round_trip():
    task, team, lrn = _learner("mpe/spread")
    pol = lrn.policy()
    low, high = task.spec.padded_bounds()
    back = TeamPolicy.from_arrays(pol.to_arrays("x"), "x", "continuous", low, high)
    obs = np.ones((3, 18), np.float32)
    np.testing.assert_array_equal(back.mean_action(obs), pol.mean_action(obs))
