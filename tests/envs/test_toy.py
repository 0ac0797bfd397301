"""The PAR testbed (toy/par-coverage): its closed forms against the environment, its
exact evaluation, and the dataset's coverage as documented."""

from __future__ import annotations

import numpy as np
import pytest

from plcql_ray.envs import get_task
from plcql_ray.envs.rollout import TaskEnv, episode_returns, random_policy
from plcql_ray.envs.toy import SAFE, p_risky, risky_reward


@pytest.mark.parametrize("task_id", ["toy/par-coverage", "toy/par-coverage-n5"])
def test_random_reference_is_the_uniform_policys_exact_expected_return(task_id):
    task = get_task(task_id)
    returns = episode_returns(TaskEnv(task), random_policy(task), 20_000, seed=0)
    ref = task.spec.reference_returns["random"]
    assert abs(returns.mean() - ref) < 4 * returns.std() / np.sqrt(len(returns))
    p = 1 / (1 + np.exp(-6.0))  # P(risky) with every start action at 1
    best = ((p + (1 - p) * SAFE) + ((1 - p) * 0.43 + p * SAFE)) / 2
    assert task.spec.reference_returns["expert"] == pytest.approx(best)


def test_sparse_reward_by_hand():
    # d = (1, 0, 0): 0.15 + 0.28; d = (1, 1, 1): 0.15 + 0.84 - 0.5 * 3; negatives count 0
    np.testing.assert_allclose(
        risky_reward("sparse", np.array([[1, 0, 0], [1, 1, 1], [-1, -1, 0.5]])),
        [0.43, -0.51, 0.15 + 0.14],
        rtol=1e-12,
    )
    np.testing.assert_allclose(risky_reward("covered", np.array([1.0, -0.5, -0.5])), 0.0)


def test_exact_values_follow_the_episode():
    task = get_task("toy/par-coverage")

    def policy(go: float, at_risky: list[float]):
        def act(obs):  # obs (B, n, O): go at start, at_risky in risky states, 0 elsewhere
            hot = obs[:, 0].argmax(-1) % 3
            out = np.zeros(obs.shape[:2] + (1,))
            out[hot == 0] = go
            out[hot == 2] = np.asarray(at_risky)[:, None]
            return out

        return act

    p1 = float(p_risky(np.ones(3)))
    all_in = task.exact_values(policy(1.0, [1, 1, 1]))
    assert all_in["covered"] == pytest.approx(p1 + (1 - p1) * SAFE)
    assert all_in["sparse"] == pytest.approx(p1 * -0.51 + (1 - p1) * SAFE)
    stay = task.exact_values(policy(-1.0, [1, 1, 1]))
    assert stay["sparse"] == pytest.approx((1 - p1) * -0.51 + p1 * SAFE)
    p = float(p_risky(np.full(3, 0.2)))  # sigmoid(1.2)
    one = task.exact_values(policy(0.2, [1, 0, 0]))
    assert one["sparse"] == pytest.approx(p * 0.43 + (1 - p) * SAFE)
    assert one["covered"] == pytest.approx(p / 3 + (1 - p) * SAFE)
    # the environment played with that policy gives the same expectation per kind
    env, act = task.make_env(), policy(0.2, [1, 0.5, 0])
    got: dict[str, list[float]] = {}
    for seed in range(4000):
        obs, info = env.reset(seed=seed)
        kind, total, done = info["agent_0"]["kind"], 0.0, False
        while not done:
            o = np.stack([obs[a] for a in env.possible_agents])[None]
            a = act(o)[0]
            obs, rew, term, _, _ = env.step({ag: a[i] for i, ag in enumerate(env.possible_agents)})
            total += rew["agent_0"]
            done = term["agent_0"]
        got.setdefault(kind, []).append(total)
    exact = task.exact_values(act)
    for kind, returns in got.items():
        r = np.asarray(returns)
        assert abs(r.mean() - exact[kind]) < 4 * r.std() / np.sqrt(len(r)) + 1e-9, kind
    assert len(got) == 2


def test_coverage_dataset_holds_what_the_design_says(tmp_path):
    from plcql_ray.data import validate_dataset
    from plcql_ray.data.collect import collect
    from plcql_ray.data.reader import load_arrays

    card = collect("toy/par-coverage", "coverage", 4000, tmp_path / "d", progress=False)
    validate_dataset(tmp_path / "d")
    assert card.episode_length == 2 and card.transitions == 4000
    a = load_arrays(tmp_path / "d")
    hot = a["state"].argmax(-1)  # kind * 3 + position
    acts = a["actions"][..., 0]
    sparse = acts[hot == 5]  # sparse kind, risky position
    covered = acts[hot == 2]
    assert len(sparse) > 400 and len(covered) > 400
    # sparse: at most one agent away from the joint mode, every agent deviating sometimes
    away = np.abs(sparse) > 0.15
    assert away.sum(1).max() == 1 and (away.sum(0) > 0.15 * len(sparse)).all()  # ~23% each
    # covered: around the poor mode, and the improving orthant (every a_i > 0) reached
    # jointly by the uniform part (30% x 1/8 of the rows)
    assert abs(np.median(covered) + 0.5) < 0.1
    assert (covered > 0).all(1).mean() > 0.02
    # the start's mean action picks the next position: both are in the data
    nxt = a["next_state"].argmax(-1)[hot % 3 == 0] % 3
    assert 0.4 < (nxt == 2).mean() < 0.6


def test_the_agents_testbed_adds_an_uneven_kind_where_agent_0_does_not_count(tmp_path):
    """toy/par-agents: the uneven kind's reward ignores agent 0; its exact value and
    reference returns by hand; its dataset keeps agent 0 at one point while agents 1..n-1
    reach the good corner together."""
    from plcql_ray.data.collect import collect
    from plcql_ray.data.reader import load_arrays

    np.testing.assert_allclose(
        risky_reward("uneven", np.array([[-1.0, 1, 1], [1, 1, -0.5]])), [1.0, 0.25]
    )
    task = get_task("toy/par-agents")
    assert task.kinds == ("covered", "sparse", "uneven") and task.spec.n_agents == 3
    assert get_task("toy/par-agents-n5").spec.n_agents == 5
    p1 = float(p_risky(np.ones(3)))
    best = ((p1 + (1 - p1) * SAFE) * 2 + ((1 - p1) * 0.43 + p1 * SAFE)) / 3
    assert task.spec.reference_returns["expert"] == pytest.approx(best)

    def act(obs):  # go risky; there agent 0 at -1, the others at 1
        out = np.ones(obs.shape[:2] + (1,))
        out[obs[:, 0].argmax(-1) % 3 == 2, 0] = -1.0
        return out

    assert task.exact_values(act)["uneven"] == pytest.approx(p1 + (1 - p1) * SAFE)

    collect("toy/par-agents", "coverage", 6000, tmp_path / "d", progress=False)
    a = load_arrays(tmp_path / "d")
    hot = a["state"].argmax(-1)
    uneven = a["actions"][..., 0][hot == 8]  # uneven kind, risky position
    assert len(uneven) > 400
    assert np.abs(uneven[:, 0]).max() < 0.2  # agent 0 never moves
    assert (uneven[:, 1:] > 0).all(1).mean() > 0.05  # the others reach the corner together
