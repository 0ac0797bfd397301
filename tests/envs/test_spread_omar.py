"""mpe/spread-omar: mpe2's spread world with OMAR's cooperative-navigation reward."""

from __future__ import annotations

import numpy as np
import pytest

from plcql_ray.envs import get_task


def _place(env, agents, landmarks):
    world = env.unwrapped.world
    for a, p in zip(world.agents, agents):
        a.state.p_pos = np.asarray(p, float)
    for lm, p in zip(world.landmarks, landmarks):
        lm.state.p_pos = np.asarray(p, float)
    return env.unwrapped.scenario, world


def test_reward_is_omars_inverse_distance_with_cap_and_collisions():
    task = get_task("mpe/spread-omar")
    env = task.make_env()
    env.reset(seed=0)
    # landmark 0 is 0.05 from agent 0 (1/0.05 = 20, capped at 10), landmark 1 is 1.0
    # from agent 1 (1.0), landmark 2 is 2.0 from agent 2 (0.5); no two agents overlap
    sc, world = _place(env, [(0, 0), (1, 0), (0, 1)], [(0, 0.05), (2, 0), (0, 3)])
    for agent in world.agents:
        assert sc.reward(agent, world) == pytest.approx(11.5)
    # agent 1 moves to 0.2 from agent 0 (sizes 0.15 + 0.15 = 0.3: they collide): both pay 5
    sc, world = _place(env, [(0, 0), (0.2, 0), (0, 1)], [(0, 0.05), (2, 0), (0, 3)])
    cover = 10.0 + 1 / 1.8 + 0.5  # landmark 1's nearest agent is now 1.8 away
    r = [sc.reward(a, world) for a in world.agents]
    assert r == pytest.approx([cover - 5, cover - 5, cover])
    env.close()


def test_step_rewards_are_the_scenarios_alone_and_the_spec_matches_spread():
    task = get_task("mpe/spread-omar")
    spread = get_task("mpe/spread")
    assert task.spec.obs_sizes == spread.spec.obs_sizes
    # OMAR's action: a 2-D force in [-1, 1]^2 (mpe2's spread: five components in [0, 1])
    assert task.spec.action_sizes == (2, 2, 2)
    assert task.spec.action_low == ((-1.0, -1.0),) * 3
    assert task.spec.action_high == ((1.0, 1.0),) * 3
    assert task.training_defaults() == {"reward_scale": pytest.approx(1 / 3),
                                        "state_source": "obs"}
    env = task.make_env()
    env.reset(seed=3)
    obs, rew, term, trunc, _ = env.step({a: np.full(2, 0.5, np.float32) for a in env.agents})
    sc, world = env.unwrapped.scenario, env.unwrapped.world
    # no mixing with a global reward (mpe2's local_ratio): exactly the scenario's value
    for name, agent in zip(env.possible_agents, world.agents):
        assert rew[name] == pytest.approx(sc.reward(agent, world))
    env.close()


def test_reference_returns_come_with_the_shipped_behaviour_policy():
    from plcql_ray.behaviour.store import reference_returns

    refs = reference_returns(get_task("mpe/spread-omar"))
    assert refs["random"] is not None and refs["expert"] is not None
    assert refs["expert"] > refs["random"] > 0  # OMAR's reward is mostly positive


def test_the_2d_force_moves_agents_as_mpe2s_five_components_do():
    # the same start (same seed), u = (0.7, -0.4) against mpe2 spread's (0, 0, 0.7, 0.4, 0),
    # and u = (-1.5, 0.2), clipped to (-1, 0.2), against (0, 1, 0, 0, 0.2): same world
    omar, spread = get_task("mpe/spread-omar").make_env(), get_task("mpe/spread").make_env()
    o1, _ = omar.reset(seed=7)
    o2, _ = spread.reset(seed=7)
    for u, five in (((0.7, -0.4), (0, 0, 0.7, 0.4, 0)), ((-1.5, 0.2), (0, 1, 0, 0, 0.2))):
        o1, *_ = omar.step({a: np.array(u, np.float32) for a in omar.agents})
        o2, *_ = spread.step({a: np.array(five, np.float32) for a in spread.agents})
        for a in omar.possible_agents:
            np.testing.assert_allclose(o1[a], o2[a], rtol=1e-6, atol=1e-6)
    vel = omar.unwrapped.world.agents[0].state.p_vel
    # damping 0.25, dt 0.1, sensitivity 5: v1 = 5 u1 dt, v2 = 0.75 v1 + 5 u2 dt
    np.testing.assert_allclose(vel, 0.75 * 0.5 * np.array([0.7, -0.4])
                               + 0.5 * np.array([-1.0, 0.2]), atol=1e-9)
    omar.close()
    spread.close()
