"""MPE tasks from the ``mpe2`` package (PettingZoo parallel API)."""

from __future__ import annotations

from importlib.metadata import version

import numpy as np

from plcql_ray.envs.registry import Task, TaskSpec, register_task


class MPESpread(Task):
    """Cooperative navigation: mpe2 ``simple_spread_v3``.

    All N agents learn. Continuous actions are mpe2's Box(0, 1, (5,)) (no-op, left,
    right, down, up forces); ``discrete=True`` uses mpe2's Discrete(5) with the same
    five moves, all always legal. The global state is the concatenation of the agents'
    observations, as in CFCQL; the team reward is the sum of the agents' rewards.
    """

    def __init__(self, n_agents: int = 3, max_cycles: int = 25, local_ratio: float = 0.5,
                 discrete: bool = False):
        from mpe2 import simple_spread_v3

        self._module = simple_spread_v3
        self._kwargs = dict(
            N=n_agents, max_cycles=max_cycles, local_ratio=local_ratio,
            continuous_actions=not discrete,
        )
        env = self.make_env()
        agents = tuple(env.possible_agents)
        obs_sizes = tuple(int(env.observation_space(a).shape[0]) for a in agents)
        spaces = [env.action_space(a) for a in agents]
        task_id = "mpe/spread" if n_agents == 3 else f"mpe/spread-n{n_agents}"
        if discrete:
            task_id += "-discrete"
            actions = dict(action_kind="discrete", action_sizes=(1,) * len(agents),
                           num_actions=tuple(int(s.n) for s in spaces))
        else:
            actions = dict(
                action_kind="continuous",
                action_sizes=tuple(int(s.shape[0]) for s in spaces),
                action_low=tuple(tuple(float(x) for x in s.low) for s in spaces),
                action_high=tuple(tuple(float(x) for x in s.high) for s in spaces),
            )
        self.spec = TaskSpec(
            task_id=task_id,
            agent_ids=agents,
            obs_sizes=obs_sizes,
            **actions,
            state_size=int(sum(obs_sizes)),
            episode_length=max_cycles,
            env_settings={"env": "mpe2.simple_spread_v3", **self._kwargs},
            reference_returns={
                "random": None, "expert": None,
                **SPREAD_REFERENCE_RETURNS.get((n_agents, discrete), {}),
            },
        )
        env.close()

    def make_env(self, seed: int | None = None):
        return self._module.parallel_env(**self._kwargs)

    def state(self, env, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([obs[a] for a in self.spec.agent_ids]).astype(np.float32)

    def package_versions(self) -> dict[str, str]:
        return {p: version(p) for p in ("mpe2", "pettingzoo", "gymnasium")}


# Mean episode return (sum over agents, 25 steps) of the uniform-random policy over
# 1000 episodes, seed 0 (`python -m plcql_ray.data reference --task T`).
# The expert reference comes with the behaviour policies.
SPREAD_REFERENCE_RETURNS: dict[tuple[int, bool], dict[str, float | None]] = {
    (3, False): {"random": -74.868, "expert": None},
    (3, True): {"random": -78.878, "expert": None},  # discrete actions, same protocol
}


register_task(r"mpe/spread", "mpe/spread", lambda m: MPESpread(3))
register_task(
    r"mpe/spread-n(?P<n>[1-9][0-9]*)", "mpe/spread-n6", lambda m: MPESpread(int(m["n"]))
)
register_task(r"mpe/spread-discrete", "mpe/spread-discrete",
              lambda m: MPESpread(3, discrete=True))
register_task(r"mpe/spread-n(?P<n>[1-9][0-9]*)-discrete", "mpe/spread-n6-discrete",
              lambda m: MPESpread(int(m["n"]), discrete=True))
