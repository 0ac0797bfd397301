"""MPE tasks from the ``mpe2`` package (PettingZoo parallel API)."""

from __future__ import annotations

from importlib.metadata import version

import numpy as np

from plcql_ray.envs.task import Task, TaskSpec, register_task


def _action_fields(spaces, discrete: bool) -> dict:
    if discrete:
        return dict(
            action_kind="discrete",
            action_sizes=(1,) * len(spaces),
            num_actions=tuple(int(s.n) for s in spaces),
        )
    return dict(
        action_kind="continuous",
        action_sizes=tuple(int(s.shape[0]) for s in spaces),
        action_low=tuple(tuple(float(x) for x in s.low) for s in spaces),
        action_high=tuple(tuple(float(x) for x in s.high) for s in spaces),
    )


class MPETask(Task):
    """Shared plumbing of the mpe2 tasks (PettingZoo parallel envs, 25-step episodes)."""

    _module = None
    _kwargs: dict = {}

    def training_defaults(self) -> dict:
        """CFCQL (on OMAR's MPE, ``shared_reward=False``) trains on agent 0's own reward;
        our team reward sums the n learning agents' rewards, so 1/n restores that scale,
        exactly agent 0's reward on tag and world (mpe2's adversaries share theirs). The
        critic's state is the learning agents' observations concatenated, as CFCQL builds
        it (tag and world store ``env.state()``)."""
        return {"reward_scale": 1.0 / self.spec.n_agents, "state_source": "obs"}

    def make_env(self, seed: int | None = None, render_mode: str | None = None):
        """``render_mode="rgb_array"``: frames from mpe2's own renderer (pygame, off
        screen)."""
        extra = {} if render_mode is None else {"render_mode": render_mode}
        return self._module.parallel_env(**self._kwargs, **extra)

    def package_versions(self) -> dict[str, str]:
        return {p: version(p) for p in ("mpe2", "pettingzoo", "gymnasium")}

    def _references(self, task_id: str, random: float | None = None) -> dict:
        """What the registry itself knows (the uniform-random return where measured);
        the shipped behaviour bundles add the rest (``behaviour.store.reference_returns``)."""
        return {"random": random, "expert": None}


class MPESpread(MPETask):
    """Cooperative navigation: mpe2 ``simple_spread_v3``.

    All N agents learn. Continuous actions are mpe2's Box(0, 1, (5,)) (no-op, left,
    right, down, up forces); ``discrete=True`` uses mpe2's Discrete(5) with the same
    five moves, all always legal. The global state is the concatenation of the agents'
    observations, as in CFCQL; the team reward is the sum of the agents' rewards.
    """

    def __init__(
        self,
        n_agents: int = 3,
        max_cycles: int = 25,
        local_ratio: float = 0.5,
        discrete: bool = False,
    ):
        from mpe2 import simple_spread_v3

        self._module = simple_spread_v3
        self._kwargs = dict(
            N=n_agents,
            max_cycles=max_cycles,
            local_ratio=local_ratio,
            continuous_actions=not discrete,
        )
        task_id = "mpe/spread" if n_agents == 3 else f"mpe/spread-n{n_agents}"
        if discrete:
            task_id += "-discrete"
        self.spec = self._spread_spec(
            task_id,
            discrete,
            {"env": "mpe2.simple_spread_v3"},
            SPREAD_RANDOM_RETURNS.get((n_agents, discrete)),
        )

    def _spread_spec(
        self, task_id: str, discrete: bool, settings: dict, random_return: float | None, **fields
    ) -> TaskSpec:
        """The spec of a spread world (every agent learns; the state is the agents'
        observations concatenated), read from the env ``make_env`` builds."""
        env = self.make_env()
        agents = tuple(env.possible_agents)
        obs_sizes = tuple(int(env.observation_space(a).shape[0]) for a in agents)
        spaces = [env.action_space(a) for a in agents]
        env.close()
        return TaskSpec(
            task_id=task_id,
            agent_ids=agents,
            obs_sizes=obs_sizes,
            **_action_fields(spaces, discrete),
            state_size=int(sum(obs_sizes)),
            episode_length=self._kwargs["max_cycles"],
            env_settings={**settings, **self._kwargs},
            reference_returns=self._references(task_id, random_return),
            **fields,
        )

    def state(self, env, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([obs[a] for a in self.spec.agent_ids]).astype(np.float32)

    def training_defaults(self) -> dict:
        """mpe2's spread reward (negative distances) is not OMAR's cooperative navigation
        (positive inverse distances, what CFCQL trained on), so there is no CFCQL scale
        to restore: the team reward is used as stored. Measured on medium-replay (seed
        0, 1000 updates, 100 episodes): 1/3 of it let the critic's TD error grow 30x
        under CFCQL's alpha and scored 13.8, as stored 33.5. ``mpe/spread-omar`` (the
        results issue) is the task where 1/n gives CFCQL's own scale.

        With N agents the team reward sums N rewards that each hold half the (N-landmark)
        global distance term, so it grows faster than N: 9.3x the 3-agent one at N = 12
        (uniform random, 1000 episodes: -711.3 against -74.9). As stored, on spread-n12
        medium-replay the TD loss was 110 against a penalty of 22 (the 3-agent task: 3.3
        against 17.9) and the actors saturated below random within 1,000 updates
        (docs/results.md). 3 / N keeps the sum at three agents' worth of reward, the
        scale CFCQL's alpha was measured at here (1 for the 3-agent task)."""
        return {"reward_scale": 3.0 / self.spec.n_agents, "state_source": "obs"}


# OMAR's cooperative navigation (the paper's CN, through mpe2's scenario API) ------------

OMAR_COVER_CAP = 10.0  # per-landmark cap of 1 / (nearest agent's distance)
OMAR_COLLISION = 5.0  # penalty per other agent an agent overlaps


def _omar_world_class():
    """mpe2's ``World`` with the original MPE's integration order (see
    ``_omar_spread_module``): velocity (damping, then force / mass x dt), then position
    with the new velocity. Forces, contacts and observations are mpe2's."""
    from mpe2._mpe_utils.core import World

    class OmarWorld(World):
        def integrate_state(self, p_force) -> None:
            for i, entity in enumerate(self.entities):
                if not entity.movable:
                    continue
                st = entity.state
                st.p_vel = st.p_vel * (1 - self.damping)
                if p_force[i] is not None:
                    st.p_vel = st.p_vel + (p_force[i] / entity.mass) * self.dt
                if entity.max_speed is not None:
                    speed = float(np.sqrt(np.square(st.p_vel[0]) + np.square(st.p_vel[1])))
                    if speed > entity.max_speed:
                        st.p_vel = st.p_vel / speed * entity.max_speed
                st.p_pos = st.p_pos + st.p_vel * self.dt

    return OmarWorld


def _force_spaces(env) -> None:
    """OMAR's continuous action: a 2-D force in [-1, 1]^2 for every silent agent."""
    from gymnasium import spaces

    for a in env.world.agents:
        if not a.silent:
            raise ValueError(f"{a.name} speaks: OMAR's 2-D force is for silent agents")
        env.action_spaces[a.name] = spaces.Box(-1.0, 1.0, (env.world.dim_p,), np.float32)


def _force_as_five(action):
    """OMAR's force u enters mpe2's ``_set_action`` as its five components (0, max(-u_x,
    0), max(u_x, 0), max(-u_y, 0), max(u_y, 0)), which give exactly the force u."""
    u = np.clip(np.asarray(action[0], np.float64), -1.0, 1.0)
    five = np.array([0.0, max(-u[0], 0.0), max(u[0], 0.0), max(-u[1], 0.0), max(u[1], 0.0)])
    return [five, *action[1:]]


class OmarForceActions:
    """Mixin for an mpe2 env whose continuous actions are OMAR's 2-D force (``_force_spaces``
    sets the spaces): each action enters mpe2's own ``_set_action`` as its five components."""

    def _set_action(self, action, agent, action_space, time=None):
        if self.continuous_actions and agent.movable:
            action = _force_as_five(action)
        super()._set_action(action, agent, action_space, time)


def _as_module(raw_env, name: str):
    """What ``MPETask`` expects of an mpe2 module: a ``parallel_env`` factory (and a name)."""
    from mpe2._mpe_utils.simple_env import make_env
    from pettingzoo.utils.conversions import parallel_wrapper_fn

    factory = parallel_wrapper_fn(make_env(raw_env))
    return type("module", (), {"__name__": name, "parallel_env": staticmethod(factory)})


def _omar_spread_module():
    """An mpe2 ``simple_spread`` whose reward is OMAR's (and CFCQL's) modified one.

    Built from mpe2's own parts: its ``Scenario`` (world, observations, collisions
    unchanged) with ``reward`` overridden, and its ``SimpleEnv`` with ``local_ratio=None``
    so that each agent's reward is exactly the scenario's: the sum over landmarks of
    ``min(1 / d_min, 10)`` (``d_min`` the nearest agent's distance) minus 5 for each other
    agent it collides with. Mostly positive, where mpe2's is a negative distance.

    Actions are OMAR's too: the original MPE's continuous action, a 2-D force u in
    [-1, 1]^2 (times the agent's sensitivity, 5). mpe2's five components (no-op, left,
    right, down, up) move the agent by (right - left, up - down) only, so three of their
    five directions do nothing; u enters mpe2's own ``_set_action`` as the five
    components (0, max(-u_x, 0), max(u_x, 0), max(-u_y, 0), max(u_y, 0)), which give
    exactly that force. (With the five, a critic trained on OMAR's reward extrapolated
    along the directions that do nothing and drove the actors to all-ones, no force:
    docs/results.md.)

    And OMAR's physics: the original MPE's ``World.integrate_state`` updates an agent's
    velocity (damping, then force / mass x dt) and *then* moves it with the new velocity.
    mpe2 moves the position with the old velocity first, so there an action reaches the
    position, and this reward, one step later: the reward of step t does not depend on
    the action of step t at all. ``OmarWorld`` restores the original order; forces,
    damping, contacts and observations are mpe2's.
    """
    from gymnasium.utils import EzPickle
    from mpe2._mpe_utils.simple_env import SimpleEnv
    from mpe2.simple_spread.simple_spread import Scenario

    OmarWorld = _omar_world_class()

    class OmarScenario(Scenario):
        _cover_key: tuple = ()
        _cover = 0.0

        def cover(self, world) -> float:
            """The landmarks' cover term, the same for every agent: computed once per
            world state (N^2 distances instead of N^3 for the N agents' rewards; the
            same arithmetic, so the same value to the bit)."""
            key = tuple(e.state.p_pos.tobytes() for e in (*world.agents, *world.landmarks))
            if key != self._cover_key:
                rew = 0.0
                for lm in world.landmarks:
                    d = min(
                        float(np.linalg.norm(a.state.p_pos - lm.state.p_pos)) for a in world.agents
                    )
                    rew += OMAR_COVER_CAP if d * OMAR_COVER_CAP <= 1.0 else 1.0 / d
                self._cover_key, self._cover = key, rew
            return self._cover

        def reward(self, agent, world) -> float:
            rew = self.cover(world)
            if agent.collide:
                rew -= OMAR_COLLISION * sum(
                    1 for a in world.agents if a is not agent and self.is_collision(a, agent)
                )
            return rew

    class raw_env(OmarForceActions, SimpleEnv, EzPickle):  # noqa: N801  (PettingZoo's naming)
        def __init__(
            self,
            N: int = 3,
            max_cycles: int = 25,
            continuous_actions: bool = False,
            render_mode: str | None = None,
        ):
            EzPickle.__init__(
                self,
                N=N,
                max_cycles=max_cycles,
                continuous_actions=continuous_actions,
                render_mode=render_mode,
            )
            scenario = OmarScenario()
            world = scenario.make_world(N)
            world.__class__ = OmarWorld  # same state, OMAR's integration order
            SimpleEnv.__init__(
                self,
                scenario=scenario,
                world=world,
                render_mode=render_mode,
                max_cycles=max_cycles,
                continuous_actions=continuous_actions,
                local_ratio=None,
            )
            self.metadata["name"] = "simple_spread_omar"
            if continuous_actions:  # OMAR's 2-D force (spread's agents are silent)
                _force_spaces(self)

    return _as_module(raw_env, "mpe2.simple_spread_v3 (OMAR reward)")


def _omar_tag_module():
    """mpe2's ``simple_tag`` (world, reward, observations unchanged) with OMAR's 2-D
    force actions and the original MPE's integration order, as ``mpe/spread-omar`` has:
    the predator-prey task CFCQL trained on (3 predators, 1 faster prey, 2 obstacles;
    every agent silent)."""
    from mpe2.simple_tag.simple_tag import raw_env as TagEnv

    OmarWorld = _omar_world_class()

    class raw_env(OmarForceActions, TagEnv):  # noqa: N801  (PettingZoo's naming)
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.world.__class__ = OmarWorld  # same state, OMAR's integration order
            self.metadata["name"] = "simple_tag_omar"
            if self.continuous_actions:
                _force_spaces(self)

    return _as_module(raw_env, "mpe2.simple_tag_v3 (OMAR actions and physics)")


def _omar_world_module():
    """OMAR's and CFCQL's ``simple_world`` on mpe2's API: mpe2's ``simple_world_comm``
    world (its agents, obstacle, food and forests, sizes and speeds) with OMAR's cast and
    rules, written here from OMAR's scenario:

    - 3 predators and 1 prey, every agent silent and with the leader's view (each sees
      every other agent, in a forest or not): no communication actions;
    - a predator's observation: its velocity and position, the obstacle, food and
      forests relative to it, the other agents relative to it, the prey's velocity, and
      whether it is in each forest (+1 / -1): 24 entries (the prey's: 22);
    - the predators' reward, shared: -0.1 x the sum over predators of the distance to
      the nearest prey, +5 for every (prey, predator) pair in contact;
    - the prey's: +0.1 x its distance to each predator, -5 per predator touching it, the
      boundary penalty, +2 per food it touches, +0.05 x its distance to the nearest food;
    - OMAR's 2-D force actions and the original MPE's integration order, as
      ``mpe/spread-omar`` and ``mpe/tag-omar`` have.
    """
    from gymnasium.utils import EzPickle
    from mpe2._mpe_utils.simple_env import SimpleEnv
    from mpe2.simple_world_comm.simple_world_comm import ExtendedWorld, Scenario

    class OmarExtendedWorld(_omar_world_class(), ExtendedWorld):
        """simple_world_comm's world (food, forests) with OMAR's integration order."""

    def dist(a, b) -> float:
        return float(np.sqrt(np.sum(np.square(a.state.p_pos - b.state.p_pos))))

    class OmarWorldScenario(Scenario):
        def make_world(self):
            world = super().make_world(
                num_good_agents=1, num_adversaries=3, num_landmarks=1, num_food=2, num_forests=2
            )
            for agent in world.agents:
                agent.leader, agent.silent = True, True
            return world

        def adversary_reward(self, agent, world) -> float:
            prey, preds = self.good_agents(world), self.adversaries(world)
            rew = -0.1 * sum(min(dist(p, adv) for p in prey) for adv in preds)
            if agent.collide:
                rew += 5.0 * sum(1 for p in prey for adv in preds if self.is_collision(p, adv))
            return rew

        def agent_reward(self, agent, world) -> float:
            preds = self.adversaries(world)
            rew = 0.1 * sum(dist(agent, adv) for adv in preds)
            if agent.collide:
                rew -= 5.0 * sum(1 for adv in preds if self.is_collision(adv, agent))
            for x in np.abs(agent.state.p_pos):
                rew -= 2.0 * (
                    0.0 if x < 0.9 else (x - 0.9) * 10 if x < 1.0 else min(np.exp(2 * x - 2), 10)
                )
            rew += 2.0 * sum(1 for f in world.food if self.is_collision(agent, f))
            return rew + 0.05 * min(dist(f, agent) for f in world.food)

        def observation(self, agent, world) -> np.ndarray:
            pos = agent.state.p_pos
            parts = [agent.state.p_vel, pos]
            parts += [lm.state.p_pos - pos for lm in world.landmarks if not lm.boundary]
            others = [o for o in world.agents if o is not agent]
            parts += [o.state.p_pos - pos for o in others]  # every agent sees all (leader)
            parts += [o.state.p_vel for o in others if not o.adversary]
            parts += [
                np.array([1.0 if self.is_collision(agent, f) else -1.0]) for f in world.forests
            ]
            return np.concatenate(parts)

    class raw_env(OmarForceActions, SimpleEnv, EzPickle):  # noqa: N801  (PettingZoo's naming)
        def __init__(
            self,
            max_cycles: int = 25,
            continuous_actions: bool = False,
            render_mode: str | None = None,
        ):
            EzPickle.__init__(
                self,
                max_cycles=max_cycles,
                continuous_actions=continuous_actions,
                render_mode=render_mode,
            )
            scenario = OmarWorldScenario()
            world = scenario.make_world()
            world.__class__ = OmarExtendedWorld  # same state, OMAR's integration order
            SimpleEnv.__init__(
                self,
                scenario=scenario,
                world=world,
                render_mode=render_mode,
                max_cycles=max_cycles,
                continuous_actions=continuous_actions,
            )
            self.metadata["name"] = "simple_world_omar"
            if continuous_actions:
                _force_spaces(self)

    return _as_module(
        raw_env, "mpe2.simple_world_comm_v3 world, OMAR's simple_world cast and rules"
    )


class MPESpreadOmar(MPESpread):
    """``mpe/spread-omar`` (``-nN``: N agents and N landmarks): the paper's cooperative
    navigation (OMAR's reward).

    Same world, observations and state as ``mpe/spread``; OMAR's actions, a 2-D force
    in [-1, 1]^2 per agent, OMAR's physics (the original MPE's integration order), and
    OMAR's reward ``sum_l min(1 / d_min(l), 10) - 5 x
    collisions`` per agent (see ``_omar_spread_module``); the team reward sums the
    agents'. CFCQL trains on one agent's reward, so the training scale is 1/n as on tag
    and world (with N agents, see ``training_defaults``).
    """

    def __init__(self, n_agents: int = 3):
        self._module = _omar_spread_module()
        self._kwargs = dict(N=n_agents, max_cycles=25, continuous_actions=True)
        task_id = "mpe/spread-omar" if n_agents == 3 else f"mpe/spread-omar-n{n_agents}"
        self.spec = self._spread_spec(
            task_id,
            False,
            {
                "env": "mpe2.simple_spread_v3 scenario, OMAR reward, 2-D force actions and "
                "the original MPE's integration order (velocity, then position)",
                "cover_cap": OMAR_COVER_CAP,
                "collision_penalty": OMAR_COLLISION,
            },
            None,  # measured with the shipped behaviour bundle (1000 episodes)
            reward="sum of the agents' OMAR rewards: sum_l min(1/d_min, 10) - 5 per collision",
        )

    def training_defaults(self) -> dict:
        """1/n of the team reward is one agent's OMAR reward (CFCQL's ``rews[0]``), whose
        cover term sums N landmarks; a further 3/N keeps it at three landmarks' worth,
        the scale CFCQL's alpha was set for (as ``mpe/spread-nN``'s 3/N). 1/3 at N = 3."""
        n = self.spec.n_agents
        return {"reward_scale": 3.0 / (n * n), "state_source": "obs"}


class MPEWithOpponents(MPETask):
    """An mpe2 scenario where one side learns and the other side is a frozen policy.

    The global state is the env's own ``state()`` (every agent's observation, fixed
    agents included); the team reward is the sum of the learning agents' rewards.
    """

    def __init__(
        self, task_id: str, module, learner_prefixes: tuple[str, ...], kwargs: dict, describe: str
    ):
        self._module = module
        self._kwargs = dict(kwargs, continuous_actions=True)
        env = self.make_env()
        env.reset(seed=0)
        agents = tuple(env.possible_agents)
        learn = tuple(a for a in agents if a.startswith(learner_prefixes))
        self.opponent_ids = tuple(a for a in agents if a not in learn)
        self.opponent_obs_sizes = tuple(
            int(env.observation_space(a).shape[0]) for a in self.opponent_ids
        )
        self._opp_spaces = [env.action_space(a) for a in self.opponent_ids]
        spaces = [env.action_space(a) for a in learn]
        self.spec = TaskSpec(
            task_id=task_id,
            agent_ids=learn,
            obs_sizes=tuple(int(env.observation_space(a).shape[0]) for a in learn),
            **_action_fields(spaces, False),
            state_size=int(env.state().shape[0]),
            episode_length=self._kwargs["max_cycles"],
            state="the env's state(): every agent's observation, fixed agents included",
            env_settings={
                "env": module.__name__,
                **self._kwargs,
                "fixed_agents": list(self.opponent_ids),
                "describe": describe,
            },
            reference_returns=self._references(task_id),
        )
        env.close()

    def state(self, env, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.asarray(env.state(), np.float32)

    def opponent_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        A = max(int(s.shape[0]) for s in self._opp_spaces)
        low = np.zeros((len(self._opp_spaces), A), np.float32)
        high = np.zeros_like(low)
        for i, s in enumerate(self._opp_spaces):
            low[i, : s.shape[0]], high[i, : s.shape[0]] = s.low, s.high
        return low, high

    def opponent_env_actions(self, a: np.ndarray) -> dict[str, np.ndarray]:
        return {
            ag: a[i, : self._opp_spaces[i].shape[0]].astype(np.float32)
            for i, ag in enumerate(self.opponent_ids)
        }


def _tag() -> MPEWithOpponents:
    from mpe2 import simple_tag_v3

    return MPEWithOpponents(
        "mpe/tag",
        simple_tag_v3,
        ("adversary",),
        dict(num_good=1, num_adversaries=3, num_obstacles=2, max_cycles=25),
        "3 predators (learn) chase 1 faster prey (fixed pre-trained policy)",
    )


def _tag_omar() -> MPEWithOpponents:
    return MPEWithOpponents(
        "mpe/tag-omar",
        _omar_tag_module(),
        ("adversary",),
        dict(num_good=1, num_adversaries=3, num_obstacles=2, max_cycles=25),
        "3 predators (learn) chase 1 faster prey (fixed pre-trained policy); OMAR's 2-D "
        "force actions and the original MPE's integration order (CFCQL's tag)",
    )


def _world_omar() -> MPEWithOpponents:
    return MPEWithOpponents(
        "mpe/world-omar",
        _omar_world_module(),
        ("leadadversary", "adversary"),
        dict(max_cycles=25),
        "3 predators (learn) chase 1 faster prey (fixed pre-trained policy) among an "
        "obstacle, 2 food and 2 forests; OMAR's simple_world (CFCQL's world)",
    )


def _world() -> MPEWithOpponents:
    from mpe2 import simple_world_comm_v3

    return MPEWithOpponents(
        "mpe/world",
        simple_world_comm_v3,
        ("leadadversary", "adversary"),
        dict(
            num_good=2, num_adversaries=4, num_obstacles=1, num_food=2, num_forests=2, max_cycles=25
        ),
        "leader (9-dim action: move + say) and 3 adversaries learn; 2 good agents fixed",
    )


# Mean episode return (sum over agents, 25 steps) of the uniform-random policy over
# 1000 episodes, seed 0 (`python -m plcql_ray.data reference --task T`). The expert
# references (and tag/world's random ones, which depend on the frozen opponents) come
# with the shipped behaviour policies (plcql_ray/behaviour/weights/*.json).
SPREAD_RANDOM_RETURNS: dict[tuple[int, bool], float] = {
    (3, False): -74.868,
    (3, True): -78.878,  # discrete actions, same protocol
}


register_task(r"mpe/spread", "mpe/spread", lambda m: MPESpread(3))
register_task(r"mpe/spread-n(?P<n>[1-9][0-9]*)", "mpe/spread-n6", lambda m: MPESpread(int(m["n"])))
register_task(r"mpe/spread-discrete", "mpe/spread-discrete", lambda m: MPESpread(3, discrete=True))
register_task(
    r"mpe/spread-n(?P<n>[1-9][0-9]*)-discrete",
    "mpe/spread-n6-discrete",
    lambda m: MPESpread(int(m["n"]), discrete=True),
)
register_task(r"mpe/spread-omar", "mpe/spread-omar", lambda m: MPESpreadOmar(3))
register_task(
    r"mpe/spread-omar-n(?P<n>[1-9][0-9]*)",
    "mpe/spread-omar-n12",
    lambda m: MPESpreadOmar(int(m["n"])),
)
register_task(r"mpe/tag", "mpe/tag", lambda m: _tag())
register_task(r"mpe/tag-omar", "mpe/tag-omar", lambda m: _tag_omar())
register_task(r"mpe/world", "mpe/world", lambda m: _world())
register_task(r"mpe/world-omar", "mpe/world-omar", lambda m: _world_omar())
