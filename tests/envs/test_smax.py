"""SMAX tasks (the optional `smax` extra): spaces, legal masks, termination vs
truncation, the win flag, and the offline pipeline's episode loop over them."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("jaxmarl")

from plcql_ray.envs import get_task  # noqa: E402
from plcql_ray.envs.rollout import TaskEnv, random_policy, run_episode  # noqa: E402
from plcql_ray.envs.smax import SMAXTask  # noqa: E402


@pytest.fixture(scope="module")
def task():
    return get_task("smax/2s3z")


def test_spec_and_masks(task):
    spec = task.spec
    assert spec.n_agents == 5 and spec.action_kind == "discrete"
    assert spec.num_actions == (10,) * 5 and spec.obs_sizes == (127,) * 5
    assert spec.state_size == 120
    env = task.make_env()
    obs, _ = env.reset(seed=0)
    legal = task.legal_actions(env, obs)
    assert legal.shape == (5, 10) and legal.dtype == np.bool_
    assert legal.any(axis=1).all()  # every live ally can do something
    assert task.state(env, obs).shape == (120,)
    assert task.team_reward(np.array([0.5] * 5)) == 0.5  # one copy of the shared reward


def test_a_lost_episode_is_terminated_and_dead_allies_can_only_stop(task):
    tenv = TaskEnv(task)
    ep = run_episode(tenv, random_policy(task), np.random.default_rng(0), seed=0)
    assert ep["terminated"][-1] and not ep["truncated"][-1]
    assert not ep["terminated"][:-1].any()
    assert tenv.env.won is False  # random allies lose to the heuristic enemy
    assert ep["legal_actions"].shape == (len(ep["reward"]), 5, 10)
    last = ep["next_legal_actions"][-1]
    assert (last.sum(axis=1) == 1).any()  # a dead ally: the no-op alone


def test_the_time_limit_truncates():
    short = SMAXTask("2s3z", max_steps=3)
    tenv = TaskEnv(short)
    ep = run_episode(tenv, random_policy(short), np.random.default_rng(1), seed=1)
    assert len(ep["reward"]) == short.spec.episode_length == 4  # JaxMARL: max_steps + 1
    assert ep["truncated"][-1] and not ep["terminated"][-1]
    assert tenv.env.won is False


def test_the_win_flag_when_every_enemy_falls(task):
    env = task.make_env()
    env.reset(seed=2)
    inner = env._state.state
    n = env.num_allies
    health = inner.unit_health.at[n:].set(0.0)  # every enemy at zero health
    env._state = env._state.replace(state=inner.replace(unit_health=health))
    _, rew, term, trunc, info = env.step({a: 0 for a in env.possible_agents})
    assert all(term.values()) and not any(trunc.values())
    assert env.won is True and info[env.possible_agents[0]]["won"] is True
    assert rew[env.possible_agents[0]] >= 1.0  # the win bonus


def test_evaluation_reports_the_win_rate_with_its_interval(task):
    import torch

    from plcql_ray.core.config import CoreConfig
    from plcql_ray.core.networks import DiscreteActors
    from plcql_ray.core.spec import AgentSpec
    from plcql_ray.evaluation import evaluate

    spec = AgentSpec.discrete_agents(5, 120, 127, 10)  # smax/2s3z's sizes
    cfg = CoreConfig(actor_hidden=(8,))
    torch.manual_seed(0)
    state = DiscreteActors(spec, (8,), False).state_dict()
    res = evaluate("smax/2s3z", spec, cfg, state, episodes=3, workers=1, seed=0)
    assert res.win_rate is not None and 0.0 <= res.win_rate <= 1.0
    lo, hi = res.win_ci
    assert 0.0 <= lo <= res.win_rate <= hi <= 1.0
