"""MaMuJoCo tasks from ``gymnasium-robotics`` (``mamujoco_v1``, PettingZoo parallel API)."""

from __future__ import annotations

import warnings
from importlib.metadata import version

import numpy as np

from plcql_ray.envs.task import Task, TaskSpec, register_task


class MaMuJoCoTask(Task):
    """A MuJoCo robot split into agents that each control some joints.

    Every agent receives the same team reward (the single-agent task's reward), so the
    dataset's team reward is that shared value, not a sum. The global state is the env's
    ``state()`` (the full single-agent observation); episodes are 1000 steps (truncated,
    HalfCheetah never terminates).
    """

    def __init__(
        self,
        task_id: str,
        scenario: str,
        conf: str,
        agent_obsk: int = 1,
        max_episode_steps: int = 1000,
    ):
        self._kwargs = dict(
            scenario=scenario,
            agent_conf=conf,
            agent_obsk=agent_obsk,
            max_episode_steps=max_episode_steps,
        )
        env = self.make_env()
        env.reset(seed=0)
        agents = tuple(env.possible_agents)
        spaces = [env.action_space(a) for a in agents]
        self.spec = TaskSpec(
            task_id=task_id,
            agent_ids=agents,
            obs_sizes=tuple(int(env.observation_space(a).shape[0]) for a in agents),
            action_kind="continuous",
            action_sizes=tuple(int(s.shape[0]) for s in spaces),
            action_low=tuple(tuple(float(x) for x in s.low) for s in spaces),
            action_high=tuple(tuple(float(x) for x in s.high) for s in spaces),
            state_size=int(np.asarray(env.state()).shape[0]),
            episode_length=max_episode_steps,
            reward="the shared team reward (every agent receives the same value)",
            state="the env's state(): the full single-agent MuJoCo observation",
            env_settings={"env": "gymnasium_robotics.mamujoco_v1", **self._kwargs},
            reference_returns={"random": None, "expert": None},  # bundles add theirs
        )
        env.close()

    def make_env(self, seed: int | None = None, render_mode: str | None = None):
        """``render_mode="rgb_array"``: MuJoCo's offscreen renderer; headless it needs a GL
        back end (``MUJOCO_GL=egl``, Mesa's EGL, is set where none is chosen)."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if render_mode is not None:
                import os

                os.environ.setdefault("MUJOCO_GL", "egl")
            from gymnasium_robotics import mamujoco_v1

            extra = {} if render_mode is None else {"render_mode": render_mode}
            return mamujoco_v1.parallel_env(**self._kwargs, **extra)

    def state(self, env, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.asarray(env.state(), np.float32)

    def team_reward(self, agent_rewards: np.ndarray) -> float:
        return float(agent_rewards[0])

    def package_versions(self) -> dict[str, str]:
        return {p: version(p) for p in ("gymnasium-robotics", "mujoco", "gymnasium", "pettingzoo")}


register_task(
    r"mamujoco/halfcheetah-2x3",
    "mamujoco/halfcheetah-2x3",
    lambda m: MaMuJoCoTask("mamujoco/halfcheetah-2x3", "HalfCheetah", "2x3"),
)
register_task(
    r"mamujoco/halfcheetah-6x1",
    "mamujoco/halfcheetah-6x1",
    lambda m: MaMuJoCoTask("mamujoco/halfcheetah-6x1", "HalfCheetah", "6x1"),
)
