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


# ---- the vectorised battles (evaluation and behaviour training) -------------------------


@pytest.fixture(scope="module")
def vec(task):
    return task.make_vec_env(4, seed=0)


def test_vector_env_shapes_and_auto_reset(vec):
    o, s, av = vec.reset(0)
    assert o.shape == (4, 5, 127) and s.shape == (4, 120) and av.shape == (4, 5, 10)
    assert av.dtype == np.bool_ and av.any(axis=-1).all()
    rng = np.random.default_rng(0)
    from plcql_ray.envs.rollout import random_policy_batch

    act = random_policy_batch(get_task("smax/2s3z"))
    ended = np.zeros(4, bool)
    for _ in range(102):  # every battle ends within the time limit (101 steps)
        o, s, av, r, term, trunc, won = vec.step(act(o, av, rng))
        assert r.shape == (4,) and r.dtype == np.float32
        assert not (term & trunc).any()
        ended |= term | trunc
        # a battle that ended has been replaced: every ally of the new one can act
        assert av[term | trunc].any(axis=-1).all()
    assert ended.all()


def test_vector_env_reports_a_win(vec):
    vec.reset(3)
    n = vec.num_allies
    inner = vec._state.state
    health = inner.unit_health.at[1, n:].set(0.0)  # battle 1: every enemy at zero health
    vec._state = vec._state.replace(state=inner.replace(unit_health=health))
    *_, r, term, trunc, won = vec.step(np.zeros((4, n), np.int64))
    assert term[1] and won[1] and not trunc[1] and r[1] >= 1.0  # the win bonus
    assert not won[[0, 2, 3]].any()


def test_vector_and_single_battles_are_the_same_game(task):
    """Random allies' returns from the vectorised loop and from the one-env loop agree
    within four standard errors (128 episodes each): the same battles, batched."""
    from plcql_ray.envs.rollout import (
        episode_outcomes,
        random_policy_batch,
        vector_outcomes,
    )

    rv, wv, steps = vector_outcomes(
        task.make_vec_env(32, seed=1), random_policy_batch(task), 128, seed=1
    )
    assert len(rv) == 128 and wv.dtype == np.bool_ and steps >= 128 * 20
    rs, ws = episode_outcomes(TaskEnv(task), random_policy(task), 128, seed=2)
    se = np.sqrt(rv.var() / 128 + rs.var() / 128)
    assert abs(rv.mean() - rs.mean()) < 4 * se, (rv.mean(), rs.mean(), se)
    assert not wv.any() and not ws.any()  # random allies never beat the heuristic enemy


def test_vector_outcomes_gives_each_env_its_share():
    from plcql_ray.envs.rollout import vector_outcomes

    class Fake:  # env i ends an episode every i + 1 steps with return i + 1
        num_envs = 3

        def reset(self, seed):
            self.t = np.zeros(3, int)
            return np.zeros((3, 1, 1)), np.zeros((3, 1)), np.ones((3, 1, 1), bool)

        def step(self, a):
            self.t += 1
            done = self.t % np.arange(1, 4) == 0
            z = np.zeros(3, bool)
            return (
                np.zeros((3, 1, 1)),
                np.zeros((3, 1)),
                np.ones((3, 1, 1), bool),
                np.ones(3, np.float32),
                done,
                z,
                z,
            )

    r, w, steps = vector_outcomes(Fake(), lambda o, l, g: np.zeros((3, 1)), 7, seed=0)
    # quotas 3, 2, 2: the fast env does not crowd out the slow ones
    assert sorted(r.tolist()) == [1, 1, 1, 2, 2, 3, 3] and steps == 3 * 6


def test_team_policy_batches_as_team_by_team():
    from plcql_ray.behaviour.policy import TeamPolicy

    g = np.random.default_rng(0)
    ws = [g.normal(size=(3, 4, 8)).astype(np.float32), g.normal(size=(3, 8, 5)).astype(np.float32)]
    bs = [g.normal(size=(3, 1, 8)).astype(np.float32), g.normal(size=(3, 1, 5)).astype(np.float32)]
    valid = np.ones((3, 5), bool)
    valid[2, 4] = False
    pol = TeamPolicy("discrete", ws, bs, valid=valid)
    obs = g.normal(size=(6, 3, 4)).astype(np.float32)
    legal = g.random((6, 3, 5)) < 0.7
    legal[..., 0] = True
    one = [pol.act(obs[b], legal[b], r) for r in [np.random.default_rng(1)] for b in range(6)]
    both = pol.act_batch(obs, legal, np.random.default_rng(1))
    assert np.array_equal(np.stack(one), both)
    assert (legal & valid)[np.arange(6)[:, None], np.arange(3), both].all()
    assert np.array_equal(
        pol.mean_action(obs, legal), np.stack([pol.mean_action(obs[b], legal[b]) for b in range(6)])
    )


def test_ppo_behaviour_training_learns_on_2s3z(task):
    """A short PPO run raises the team return of its own snapshots (seeded)."""
    from plcql_ray.behaviour.ppo import PPOSettings, PPOTrainer

    st = PPOSettings(
        steps=40_960, num_envs=32, rollout_steps=32, snapshots=1, eval_episodes=64, seed=0
    )
    res = PPOTrainer(task, st, progress=False).run()
    first, last = res.snapshots[0], res.snapshots[-1]
    assert first.step == 0 and last.step == 40_960
    assert last.eval_return > first.eval_return + 0.08, (first.eval_return, last.eval_return)
    assert len(res.win_curve) == len(res.snapshots)
    assert last.policy.kind == "discrete" and last.policy.n_agents == 5


def test_build_collects_cfcqls_qualities_with_win_rates(monkeypatch, tmp_path):
    """`data build` on a SMAX map: CFCQL's four qualities from the shipped behaviour
    policies, each card with the behaviour's mean return and win rate; mixed is half
    medium, half expert; everything validates."""
    from plcql_ray.data import cache, validate_dataset

    monkeypatch.setenv("PLCQL_RAY_CACHE", str(tmp_path / "cache"))
    monkeypatch.setitem(
        cache.SCALES, "tiny", {"medium-replay": 400, "medium": 300, "expert": 300, "mixed": 400}
    )
    paths = cache.build("smax/2s3z", "tiny", progress=False, log=lambda *a: None)
    assert list(paths) == ["medium-replay", "medium", "expert", "mixed"]
    cards = {q: validate_dataset(p) for q, p in paths.items()}
    for q, c in cards.items():
        assert c.quality == q and c.discrete and c.transitions >= 300
        assert 0.0 <= c.returns["win_rate"] <= 1.0
        assert c.reference_returns["expert"] > c.reference_returns["random"]
    assert cards["expert"].returns["mean"] > cards["medium"].returns["mean"]
    assert cards["expert"].returns["win_rate"] > 0.5  # the shipped expert wins most battles
    seg = cards["mixed"].generator["behaviour"]["snapshots"]
    assert set(seg) == {"medium", "expert"}
    assert "medium and expert in equal parts" in cards["mixed"].behaviour_policy


def test_a_shared_ppo_actor_ships_as_the_same_per_agent_function(task):
    import torch

    from plcql_ray.behaviour.ppo import PPOSettings, PPOTrainer

    tr = PPOTrainer(task, PPOSettings(share_actor=True, num_envs=4), progress=False)
    with torch.no_grad():
        for p in tr.actors.parameters():
            p.normal_()
    g = np.random.default_rng(0)
    obs = g.normal(size=(6, 5, 127)).astype(np.float32)
    legal = g.random((6, 5, 10)) < 0.8
    legal[..., 0] = True
    with torch.no_grad():
        want = tr.actors(torch.from_numpy(obs), torch.from_numpy(legal)).numpy()
    pol = tr.policy()
    got = pol._masked(pol._forward(obs), legal)
    assert pol.n_agents == 5
    np.testing.assert_allclose(got[legal], want[legal], rtol=1e-4, atol=1e-4)
