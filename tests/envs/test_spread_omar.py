"""OMAR's MPE tasks on mpe2: spread-omar[-nN] (OMAR's cooperative-navigation reward),
tag-omar and world-omar (CFCQL's tag and world), with OMAR's 2-D force and physics."""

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
    assert task.training_defaults() == {"reward_scale": pytest.approx(1 / 3), "state_source": "obs"}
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


def test_the_2d_force_gives_mpe2s_velocity_and_omars_integration_order():
    # the same start (same seed), u = (0.7, -0.4) against mpe2 spread's (0, 0, 0.7, 0.4, 0),
    # and u = (-1.5, 0.2), clipped to (-1, 0.2), against (0, 1, 0, 0, 0.2): the same force,
    # so the same velocities; the position then moves with the *new* velocity (the
    # original MPE's order, OMAR's data), where mpe2 moves it with the old one first
    omar, spread = get_task("mpe/spread-omar").make_env(), get_task("mpe/spread").make_env()
    omar.reset(seed=7)
    spread.reset(seed=7)
    wo, ws = omar.unwrapped.world, spread.unwrapped.world
    start = [a.state.p_pos.copy() for a in wo.agents]
    np.testing.assert_array_equal(start, [a.state.p_pos for a in ws.agents])
    moves = (((0.7, -0.4), (0, 0, 0.7, 0.4, 0)), ((-1.5, 0.2), (0, 1, 0, 0, 0.2)))
    pos_omar, pos_mpe2, v_prev = [p.copy() for p in start], [p.copy() for p in start], 0.0
    for u, five in moves:
        o1, *_ = omar.step({a: np.array(u, np.float32) for a in omar.agents})
        o2, *_ = spread.step({a: np.array(five, np.float32) for a in spread.agents})
        # damping 0.25, dt 0.1, sensitivity 5, mass 1: v' = 0.75 v + 5 clip(u) dt
        v = 0.75 * v_prev + 0.5 * np.clip(np.array(u), -1, 1)
        for i, (ao, am) in enumerate(zip(wo.agents, ws.agents)):
            np.testing.assert_allclose(ao.state.p_vel, v, atol=1e-9)
            np.testing.assert_allclose(am.state.p_vel, v, atol=1e-9)
            pos_omar[i] = pos_omar[i] + 0.1 * v  # velocity first, then position
            pos_mpe2[i] = pos_mpe2[i] + 0.1 * v_prev  # mpe2: position with the old one
            np.testing.assert_allclose(ao.state.p_pos, pos_omar[i], atol=1e-9)
            np.testing.assert_allclose(am.state.p_pos, pos_mpe2[i], atol=1e-9)
            # the observation carries them: (own velocity, own position, ...)
            name = omar.possible_agents[i]
            np.testing.assert_allclose(o1[name][:4], np.r_[v, pos_omar[i]], atol=1e-6)
            np.testing.assert_allclose(o2[name][:4], np.r_[v, pos_mpe2[i]], atol=1e-6)
        v_prev = v
    omar.close()
    spread.close()


def test_the_first_steps_reward_depends_on_its_action():
    # OMAR's order: the action of step t moves the agent within step t, so the reward of
    # step t differs between pushing toward a landmark and pushing away from it
    env = get_task("mpe/spread-omar").make_env()
    rewards = []
    for sign in (1.0, -1.0):
        env.reset(seed=1)
        world = env.unwrapped.world
        acts = {}
        for name, agent in zip(env.possible_agents, world.agents):
            d = world.landmarks[0].state.p_pos - agent.state.p_pos
            acts[name] = (sign * d / np.linalg.norm(d)).astype(np.float32)
        _, rew, *_ = env.step(acts)
        rewards.append(rew[env.possible_agents[0]])
    assert rewards[0] > rewards[1]
    env.close()


def test_many_agent_omar_spread():
    """mpe/spread-omar-nN: N agents and N landmarks, OMAR's reward, force and physics;
    trained on 3/N of one agent's reward (three landmarks' worth, as spread-nN)."""
    task = get_task("mpe/spread-omar-n12")
    spec = task.spec
    assert spec.n_agents == 12 and spec.action_sizes == (2,) * 12
    assert spec.obs_sizes == get_task("mpe/spread-n12").spec.obs_sizes
    assert spec.state_size == sum(spec.obs_sizes)
    assert task.training_defaults()["reward_scale"] == pytest.approx(3 / 144)
    env = task.make_env()
    env.reset(seed=0)
    world = env.unwrapped.world
    assert len(world.agents) == 12 and len(world.landmarks) == 12
    # every landmark covered at the cap, no collisions: each agent gets 12 x 10
    sc, world = _place(env, [(i, 0) for i in range(12)], [(i, 0.05) for i in range(12)])
    assert sc.reward(world.agents[5], world) == pytest.approx(120.0)
    env.close()


def test_tag_omar_has_omars_force_and_integration_order():
    """mpe/tag-omar: mpe2's simple_tag with a 2-D force per agent (predators and the fixed
    prey) and the original MPE's order, so a force moves its agent in the same step."""
    task = get_task("mpe/tag-omar")
    spec = task.spec
    assert spec.n_agents == 3 and spec.action_sizes == (2, 2, 2)
    assert spec.action_low == ((-1.0, -1.0),) * 3 and spec.action_high == ((1.0, 1.0),) * 3
    assert task.opponent_ids == ("agent_0",)
    low, high = task.opponent_bounds()
    np.testing.assert_array_equal(low, [[-1.0, -1.0]])
    np.testing.assert_array_equal(high, [[1.0, 1.0]])
    assert spec.obs_sizes == get_task("mpe/tag").spec.obs_sizes
    env = task.make_env()
    env.reset(seed=0)
    world = env.unwrapped.world
    # far apart: no contact forces
    spots = [(-2.0, -2.0), (2.0, -2.0), (-2.0, 2.0), (2.0, 2.0)]
    for a, p in zip(world.agents, spots):
        a.state.p_pos, a.state.p_vel = np.asarray(p, float), np.zeros(2)
    for i, lm in enumerate(world.landmarks):
        lm.state.p_pos = np.asarray((0.0, 0.5 * i), float)
    acts = {a: np.zeros(2, np.float32) for a in env.agents}
    acts["adversary_0"] = np.array([1.0, -0.5], np.float32)
    env.step(acts)
    pred = world.agents[0]
    assert pred.adversary and pred.accel == 3.0
    # velocity first: v = u x accel / mass x dt, then p += v dt (mpe2's order: p unchanged)
    v = np.array([1.0, -0.5]) * pred.accel / pred.mass * world.dt
    np.testing.assert_allclose(pred.state.p_vel, v, atol=1e-12)
    np.testing.assert_allclose(pred.state.p_pos, np.array(spots[0]) + v * world.dt, atol=1e-12)
    np.testing.assert_allclose(world.agents[1].state.p_pos, spots[1], atol=1e-12)
    env.close()


def test_world_omar_is_omars_simple_world():
    """mpe/world-omar: 3 silent predators that see everything, 1 prey; OMAR's shared
    predator reward and observation layout, checked on a placed configuration."""
    task = get_task("mpe/world-omar")
    spec = task.spec
    assert spec.agent_ids == ("leadadversary_0", "adversary_0", "adversary_1")
    assert task.opponent_ids == ("agent_0",)
    assert spec.obs_sizes == (24, 24, 24) and task.opponent_obs_sizes == (22,)
    assert spec.action_sizes == (2, 2, 2) and spec.state_size == 3 * 24 + 22
    env = task.make_env()
    env.reset(seed=0)
    u = env.unwrapped
    sc, world = u.scenario, u.world
    assert all(a.silent and a.leader for a in world.agents)
    assert "OmarWorld" in type(world).integrate_state.__qualname__  # OMAR's order
    preds, prey = world.agents[:3], world.agents[3]
    for a, p in zip(world.agents, [(0.0, 0.0), (0.5, 0.0), (-0.5, -0.5), (0.05, 0.0)]):
        a.state.p_pos, a.state.p_vel = np.asarray(p, float), np.zeros(2)
    prey.state.p_vel = np.array([0.3, -0.1])
    obstacle, food0, food1, forest0, forest1 = world.landmarks
    for lm, p in zip(
        world.landmarks, [(0.9, 0.9), (0.0, 0.6), (-0.8, 0.0), (0.0, 0.0), (-0.9, -0.9)]
    ):
        lm.state.p_pos = np.asarray(p, float)
    # prey distances to the predators: 0.05, 0.45, sqrt(0.55^2 + 0.5^2); only predator 0
    # touches it (0.05 < 0.075 + 0.045)
    d = [0.05, 0.45, float(np.hypot(0.55, 0.5))]
    for pred in preds:
        assert sc.reward(pred, world) == pytest.approx(-0.1 * sum(d) + 5.0)
    # prey: +0.1 x distances, -5 for the touch, no boundary, no food, +0.05 x nearest food
    assert sc.reward(prey, world) == pytest.approx(
        0.1 * sum(d) - 5.0 + 0.05 * float(np.hypot(0.05, 0.6))
    )
    obs = sc.observation(preds[1], world)  # predator at (0.5, 0)
    np.testing.assert_allclose(obs[:4], [0, 0, 0.5, 0])
    np.testing.assert_allclose(obs[4:14], [0.4, 0.9, -0.5, 0.6, -1.3, 0, -0.5, 0, -1.4, -0.9])
    np.testing.assert_allclose(obs[14:20], [-0.5, 0, -1.0, -0.5, -0.45, 0])  # others
    np.testing.assert_allclose(obs[20:22], [0.3, -0.1])  # the prey's velocity
    np.testing.assert_allclose(obs[22:], [-1.0, -1.0])  # 0.5 from forest 0: outside
    # predator 0 at forest 0's centre is in it (0.3 + 0.075), not in forest 1
    np.testing.assert_allclose(sc.observation(preds[0], world)[22:], [1.0, -1.0])
    env.close()
