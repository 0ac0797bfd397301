"""Task registry: the real mpe2 environments and their specs."""

from __future__ import annotations

import numpy as np
import pytest

from plcql_ray.envs import get_task, list_tasks


def test_spread_spec_matches_mpe2():
    spec = get_task("mpe/spread").spec
    assert spec.n_agents == 3 and spec.obs_sizes == (18, 18, 18) and spec.state_size == 54
    assert spec.action_kind == "continuous" and spec.action_sizes == (5, 5, 5)
    assert spec.action_low[0] == (0.0,) * 5 and spec.action_high[0] == (1.0,) * 5
    assert spec.episode_length == 25
    assert spec.reference_returns["random"] == pytest.approx(-74.868)


def test_spread_with_n_agents_and_discrete():
    assert get_task("mpe/spread-n6").spec.n_agents == 6
    d = get_task("mpe/spread-discrete").spec
    assert d.action_kind == "discrete" and d.num_actions == (5, 5, 5)
    assert d.reference_returns["random"] == pytest.approx(-78.878)
    task = get_task("mpe/spread-discrete")
    env = task.make_env()
    obs, _ = env.reset(seed=0)
    assert task.legal_actions(env, obs).shape == (3, 5) and task.legal_actions(env, obs).all()
    state = task.state(env, obs)
    assert state.shape == (54,) and np.allclose(state[:18], obs["agent_0"])


def test_unknown_task_lists_known_ones():
    with pytest.raises(KeyError, match="unknown task 'mpe/nope'; known tasks: mpe/spread"):
        get_task("mpe/nope")
    assert "mpe/spread-discrete" in list_tasks()


def test_listing_order_does_not_depend_on_which_module_registered_first():
    """A process that imports the PAR testbed (or SMAX) before the registry lists the
    tasks as one that imports nothing first: what a test sees never depends on what
    another test imported."""
    import subprocess
    import sys

    code = "import {m}\nfrom plcql_ray.envs import list_tasks\nprint(','.join(list_tasks()))"
    seen = {
        m: subprocess.run(
            [sys.executable, "-c", code.format(m=m)], capture_output=True, text=True, check=True
        ).stdout.strip()
        for m in ("plcql_ray.envs.toy", "plcql_ray.envs.smax", "plcql_ray.envs.registry")
    }
    assert len(set(seen.values())) == 1, seen
    order = seen["plcql_ray.envs.registry"].split(",")
    assert order[0] == "mpe/spread" and order[-1].startswith("toy/")
    assert [t.split("/")[0] for t in order] == sorted(
        (t.split("/")[0] for t in order), key=["mpe", "mamujoco", "smax", "toy"].index
    )


def test_tag_predators_learn_prey_is_fixed():
    task = get_task("mpe/tag")
    spec = task.spec
    assert spec.agent_ids == ("adversary_0", "adversary_1", "adversary_2")
    assert task.opponent_ids == ("agent_0",) and task.opponent_obs_sizes == (14,)
    assert spec.obs_sizes == (16, 16, 16) and spec.action_sizes == (5, 5, 5)
    env = task.make_env()
    obs, _ = env.reset(seed=0)
    s = task.state(env, obs)
    # the env's global state holds every agent's observation, the prey's included
    assert s.shape == (62,) == (spec.state_size,)
    np.testing.assert_allclose(s[-14:], obs["agent_0"])


def test_world_heterogeneous_actions_and_fixed_good_agents():
    task = get_task("mpe/world")
    spec = task.spec
    assert spec.agent_ids == ("leadadversary_0", "adversary_0", "adversary_1", "adversary_2")
    assert spec.action_sizes == (9, 5, 5, 5) and spec.act_max == 9
    assert task.opponent_ids == ("agent_0", "agent_1")
    low, high = spec.padded_bounds()
    assert high[0].sum() == 9 and high[1].sum() == 5  # padding of the 5-dim agents is 0
    assert spec.state_size == 192


@pytest.mark.parametrize(
    "task_id,n,obs_sizes,acts",
    [
        ("mamujoco/halfcheetah-2x3", 2, (12, 12), (3, 3)),
        ("mamujoco/halfcheetah-6x1", 6, (9, 9, 8, 9, 9, 8), (1,) * 6),
    ],
)
def test_mamujoco_specs_state_and_shared_reward(task_id, n, obs_sizes, acts):
    task = get_task(task_id)
    spec = task.spec
    assert spec.n_agents == n and spec.obs_sizes == obs_sizes and spec.action_sizes == acts
    assert spec.episode_length == 1000 and spec.state_size == 17
    assert spec.action_low[0][0] == -1.0 and spec.action_high[0][0] == 1.0
    env = task.make_env()
    obs, _ = env.reset(seed=0)
    assert task.state(env, obs).shape == (17,)
    _, rew, term, trunc, _ = env.step({a: env.action_space(a).sample() for a in env.agents})
    r = np.array([rew[a] for a in spec.agent_ids])
    assert np.all(r == r[0]) and task.team_reward(r) == r[0]  # shared, not summed


@pytest.mark.parametrize(
    "task_id,scale,state",
    [
        ("mpe/tag", 1 / 3, "obs"),  # 3 predators share their reward: 1/3 of the sum is agent 0's
        ("mpe/world", 1 / 4, "obs"),
        ("mpe/spread", 1.0, "obs"),  # mpe2's spread reward is not CFCQL's: used as stored
        ("mpe/spread-n12", 3 / 12, "obs"),  # ... and kept at three agents' worth with more
        ("mpe/spread-discrete", 1.0, "obs"),
        ("mamujoco/halfcheetah-2x3", 1.0, "env"),
        ("smac/3m", 1.0, "env"),  # not registered (converted data): stored as is
    ],
)
def test_training_defaults_give_cfcqls_reward_scale_and_state(task_id, scale, state):
    from plcql_ray.envs.registry import task_training_defaults

    d = task_training_defaults(task_id)
    assert d["reward_scale"] == pytest.approx(scale) and d["state_source"] == state


def test_tag_team_reward_over_three_is_agent_zeros_own():
    task = get_task("mpe/tag")
    env = task.make_env()
    rng = np.random.default_rng(0)
    nonzero = 0
    for ep in range(40):
        env.reset(seed=ep)
        while env.agents:
            _, rew, _, _, _ = env.step(
                {a: rng.uniform(0, 1, 5).astype(np.float32) for a in env.agents}
            )
            r = np.array([rew[a] for a in task.spec.agent_ids], np.float32)
            assert task.team_reward(r) / 3 == pytest.approx(r[0])
            nonzero += bool(r[0])
    assert nonzero > 0  # some collisions happened, so the equality was tested on real rewards
