"""Evaluation in the real environment: decentralised actors, parallel Ray workers.

Each worker builds the task's environment from the registry, loads the actors'
weights, and plays deterministic episodes where every agent acts on its own
observation only. Returns are turned into normalised scores with the dataset card's
reference returns: ``100 (R - R_random) / (R_expert - R_random)``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from plcql_ray.behaviour.rollout import task_env
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import ContinuousActors, DiscreteActors
from plcql_ray.core.spec import AgentSpec
from plcql_ray.envs import get_task
from plcql_ray.envs.rollout import episode_returns


@dataclass(frozen=True)
class EvalResult:
    episodes: int
    return_mean: float
    return_std: float
    score_mean: float | None  # normalised (0 random, 100 expert); None without references
    score_std: float | None
    returns: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def build_actors(spec: AgentSpec, cfg: CoreConfig, state: dict[str, Any]) -> torch.nn.Module:
    cls = DiscreteActors if spec.discrete else ContinuousActors
    actor = cls(spec, tuple(cfg.actor_hidden), cfg.share_actor)
    actor.load_state_dict({k: torch.as_tensor(v) for k, v in state.items()})
    return actor.eval()


def rollout_returns(task_id: str, spec: AgentSpec, cfg: CoreConfig, actor_state: dict,
                    episodes: int, seed: int) -> list[float]:
    """Episode returns of the deterministic decentralised actors (one process)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one env, batch-1 inference: more threads only add overhead
    try:
        return _rollout_returns(task_id, spec, cfg, actor_state, episodes, seed)
    finally:
        torch.set_num_threads(threads)  # inline in a learner's process: leave it as it was


def _rollout_returns(task_id, spec, cfg, actor_state, episodes, seed) -> list[float]:
    task = get_task(task_id)
    actor = build_actors(spec, cfg, actor_state)

    @torch.no_grad()
    def policy(obs, legal, rng):
        o = torch.as_tensor(obs).unsqueeze(0)
        if spec.discrete:
            lg = None if legal is None else torch.as_tensor(legal).unsqueeze(0)
            return actor(o, lg).argmax(-1)[0].numpy()
        return actor(o)[0][0].numpy()

    tenv = task_env(task)  # the task's shipped frozen agents play the fixed side
    try:
        return episode_returns(tenv, policy, episodes, seed).tolist()
    finally:
        tenv.close()


def evaluate(task_id: str, spec: AgentSpec, cfg: CoreConfig, actor_state: dict,
             episodes: int, workers: int, seed: int, card=None,
             num_cpus_per_worker: float = 1.0) -> EvalResult:
    """Play ``episodes`` episodes over ``workers`` parallel Ray tasks (inline without Ray)."""
    import ray

    workers = max(1, min(workers, episodes))
    per = [episodes // workers + (1 if i < episodes % workers else 0) for i in range(workers)]
    if ray.is_initialized() and workers > 1:
        fn = ray.remote(num_cpus=num_cpus_per_worker)(rollout_returns)
        state_ref = ray.put(actor_state)
        refs = [fn.remote(task_id, spec, cfg, state_ref, m, seed + 1000 * i)
                for i, m in enumerate(per) if m > 0]
        returns = [r for part in ray.get(refs) for r in part]
    else:
        returns = rollout_returns(task_id, spec, cfg, actor_state, episodes, seed)
    r = np.asarray(returns)
    scores = None
    if card is not None and card.normalised_score(0.0) is not None:
        scores = np.asarray([card.normalised_score(x) for x in r])
    return EvalResult(
        episodes=len(r), return_mean=float(r.mean()), return_std=float(r.std()),
        score_mean=None if scores is None else float(scores.mean()),
        score_std=None if scores is None else float(scores.std()),
        returns=tuple(float(x) for x in r),
    )
