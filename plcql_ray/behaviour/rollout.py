"""Episode returns of a behaviour policy in a task's real environment (reference returns,
snapshot evaluation), through the one episode loop in ``plcql_ray.envs.rollout``."""

from __future__ import annotations

import numpy as np

from plcql_ray.behaviour.policy import TeamPolicy
from plcql_ray.behaviour.store import shipped_opponent
from plcql_ray.envs.rollout import TaskEnv, episode_returns, random_policy


def task_env(task, opponent: TeamPolicy | None = None) -> TaskEnv:
    """The task's environment with its fixed agents played by ``opponent`` (default: the
    shipped frozen ones, where the task has fixed agents)."""
    if task.opponent_ids and opponent is None:
        opponent = shipped_opponent(task)
    return TaskEnv(task, opponent=opponent)


def rollout_returns(task, policy: TeamPolicy, episodes: int, seed: int,
                    opponent: TeamPolicy | None = None, deterministic: bool = False
                    ) -> np.ndarray:
    """Team return of each of ``episodes`` episodes; the first reset is seeded with ``seed``.

    ``opponent``: actors for the task's fixed agents (default: the task's shipped ones).
    ``deterministic``: the policy's mean action instead of its exploration noise.
    """
    if deterministic:
        def act(o, legal, rng):
            return policy.mean_action(o, legal)
    else:
        act = policy.act
    tenv = task_env(task, opponent)
    try:
        return episode_returns(tenv, act, episodes, seed)
    finally:
        tenv.close()


def random_returns(task, episodes: int, seed: int, opponent: TeamPolicy | None = None
                   ) -> np.ndarray:
    """Episode returns of the uniform-random policy (the 'random' reference), against
    ``opponent`` (default: the task's shipped fixed agents, where it has any)."""
    tenv = task_env(task, opponent)
    try:
        return episode_returns(tenv, random_policy(task), episodes, seed)
    finally:
        tenv.close()
