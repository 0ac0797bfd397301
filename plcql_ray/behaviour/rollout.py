"""Episode returns of a behaviour policy in a task's real environment (reference returns,
snapshot evaluation), through the one episode loop in ``plcql_ray.envs.rollout``."""

from __future__ import annotations

import numpy as np

from plcql_ray.behaviour.policy import TeamPolicy
from plcql_ray.behaviour.store import shipped_opponent
from plcql_ray.envs.rollout import (
    TaskEnv,
    episode_outcomes,
    random_policy,
    random_policy_batch,
    vector_outcomes,
)

VECTOR_ENVS = 64  # battles stepped together where a task has a vectorised env (SMAX)


def task_env(task, opponent: TeamPolicy | None = None) -> TaskEnv:
    """The task's environment with its fixed agents played by ``opponent`` (default: the
    shipped frozen ones, where the task has fixed agents)."""
    if task.opponent_ids and opponent is None:
        opponent = shipped_opponent(task)
    return TaskEnv(task, opponent=opponent)


def vectorised(task) -> bool:
    """Whether ``task`` plays its episodes batched (``make_vec_env``, no fixed agents)."""
    return hasattr(task, "make_vec_env") and not task.opponent_ids


def rollout_outcomes(
    task,
    policy: TeamPolicy | None,
    episodes: int,
    seed: int,
    opponent: TeamPolicy | None = None,
    deterministic: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Team return of each of ``episodes`` episodes, and each one's win flag where the
    task reports one (SMAX), else None. ``policy=None``: uniform random.

    ``opponent``: actors for the task's fixed agents (default: the task's shipped ones).
    ``deterministic``: the policy's mean action instead of its exploration noise.
    Tasks with a vectorised env play ``VECTOR_ENVS`` episodes at a time; the first reset
    is seeded with ``seed`` either way.
    """
    if policy is None:
        act = random_policy_batch(task) if vectorised(task) else random_policy(task)
    elif deterministic:

        def act(o, legal, rng):
            return policy.mean_action(o, legal)
    else:
        act = policy.act
    if vectorised(task):
        vec = task.make_vec_env(min(episodes, VECTOR_ENVS), seed=seed)
        returns, wins, _ = vector_outcomes(vec, act, episodes, seed)
        return returns, wins
    tenv = task_env(task, opponent)
    try:
        return episode_outcomes(tenv, act, episodes, seed)
    finally:
        tenv.close()


def rollout_returns(
    task,
    policy: TeamPolicy,
    episodes: int,
    seed: int,
    opponent: TeamPolicy | None = None,
    deterministic: bool = False,
) -> np.ndarray:
    """Team return of each of ``episodes`` episodes (see ``rollout_outcomes``)."""
    return rollout_outcomes(task, policy, episodes, seed, opponent, deterministic)[0]


def random_returns(
    task, episodes: int, seed: int, opponent: TeamPolicy | None = None
) -> np.ndarray:
    """Episode returns of the uniform-random policy (the 'random' reference), against
    ``opponent`` (default: the task's shipped fixed agents, where it has any)."""
    return rollout_outcomes(task, None, episodes, seed, opponent)[0]
