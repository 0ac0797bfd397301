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
from scipy import stats as _sps

from plcql_ray.behaviour.rollout import VECTOR_ENVS, task_env, vectorised
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import ContinuousActors, DiscreteActors
from plcql_ray.core.spec import AgentSpec
from plcql_ray.envs import get_task
from plcql_ray.envs.rollout import episode_records, vector_outcomes


@dataclass(frozen=True)
class EvalResult:
    episodes: int
    return_mean: float
    return_std: float
    score_mean: float | None  # normalised (0 random, 100 expert); None without references
    score_std: float | None
    returns: tuple[float, ...]
    # tasks with a win flag (SMAX): the fraction of episodes won and its 95% Wilson CI
    win_rate: float | None = None
    win_ci: tuple[float, float] | None = None
    lengths: tuple[int, ...] = ()  # each episode's steps, in the order of ``returns``
    wins: tuple[bool, ...] | None = None
    seed: int | None = None  # the evaluation's seed (worker i plays from seed + 1000 i)
    workers: int = 1

    PER_EPISODE = ("returns", "lengths", "wins")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def summary(self) -> dict[str, Any]:
        """The figures without the per-episode lists (a metrics row's ``eval/`` keys)."""
        return {
            k: v for k, v in self.to_dict().items() if k not in self.PER_EPISODE and v is not None
        }


def binomial_ci(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate (the report's statistics use the same)."""
    if trials <= 0:
        return float("nan"), float("nan")
    z = float(_sps.norm.ppf(0.5 + confidence / 2))
    p = successes / trials
    den = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / den
    half = z * np.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / den
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the ends
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return float(lo), float(hi)


def build_actors(spec: AgentSpec, cfg: CoreConfig, state: dict[str, Any]) -> torch.nn.Module:
    cls = DiscreteActors if spec.discrete else ContinuousActors
    actor = cls(
        spec, tuple(cfg.actor_hidden), cfg.share_actor, batch_norm=cfg.input_norm == "batch"
    )
    actor.load_state_dict({k: torch.as_tensor(v) for k, v in state.items()})
    return actor.eval()


def actor_outcomes(
    task_id: str, spec: AgentSpec, cfg: CoreConfig, actor_state: dict, episodes: int, seed: int
) -> tuple[list[float], list[bool] | None, list[int]]:
    """Episode returns, win flags where the task has them (else None) and lengths of the
    deterministic decentralised actors (one process)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one env, batch-1 inference: more threads only add overhead
    try:
        return _actor_outcomes(task_id, spec, cfg, actor_state, episodes, seed)
    finally:
        torch.set_num_threads(threads)  # inline in a learner's process: leave it as it was


def _actor_outcomes(task_id, spec, cfg, actor_state, episodes, seed):
    task = get_task(task_id)
    actor = build_actors(spec, cfg, actor_state)

    @torch.no_grad()
    def policy(obs, legal, rng):
        o = torch.as_tensor(obs).unsqueeze(0)
        if spec.discrete:
            lg = None if legal is None else torch.as_tensor(legal).unsqueeze(0)
            return actor(o, lg).argmax(-1)[0].numpy()
        return actor(o)[0][0].numpy()

    if vectorised(task):
        # vectorised battles (SMAX): up to 64 episodes step together, one actor call each
        @torch.no_grad()
        def batch_policy(obs, legal, rng):
            return actor(torch.as_tensor(obs), torch.as_tensor(legal)).argmax(-1).numpy()

        vec = task.make_vec_env(min(episodes, VECTOR_ENVS), seed=seed)
        lengths: list[int] = []
        returns, wins, _ = vector_outcomes(vec, batch_policy, episodes, seed, lengths=lengths)
        return returns.tolist(), wins.tolist(), lengths
    tenv = task_env(task)  # the task's shipped frozen agents play the fixed side
    try:
        returns, lengths, wins = episode_records(tenv, policy, episodes, seed)
        return returns.tolist(), (None if wins is None else wins.tolist()), lengths.tolist()
    finally:
        tenv.close()


def eval_parts(episodes: int, workers: int, seed: int) -> list[tuple[int, int]]:
    """(episodes, seed) of each worker's share: worker i plays its share from
    ``seed + 1000 i``. The split alone decides which episodes are played, so the same
    (episodes, workers, seed) gives the same returns however the shares are run."""
    workers = max(1, min(workers, episodes))
    per = [episodes // workers + (1 if i < episodes % workers else 0) for i in range(workers)]
    return [(m, seed + 1000 * i) for i, m in enumerate(per) if m > 0]


def evaluate(
    task_id: str,
    spec: AgentSpec,
    cfg: CoreConfig,
    actor_state: dict,
    episodes: int,
    workers: int,
    seed: int,
    card=None,
    num_cpus_per_worker: float = 1.0,
    run_parts=None,
) -> EvalResult:
    """Play ``episodes`` episodes over ``workers`` parallel shares: Ray tasks where Ray
    is running, else ``run_parts(fn, [args...])`` (e.g. a process pool), else one after
    another in this process; every way gives the same result. ``card`` (anything with
    ``normalised_score``) turns returns into normalised scores."""
    parts_args = [
        (task_id, spec, cfg, actor_state, m, s) for m, s in eval_parts(episodes, workers, seed)
    ]
    ray = _ray_if_running()
    if ray is not None and len(parts_args) > 1:
        fn = ray.remote(num_cpus=num_cpus_per_worker)(actor_outcomes)
        state_ref = ray.put(actor_state)
        parts = ray.get([fn.remote(t, sp, c, state_ref, m, s) for t, sp, c, _, m, s in parts_args])
    elif run_parts is not None and len(parts_args) > 1:
        parts = run_parts(actor_outcomes, parts_args)
    else:
        parts = [actor_outcomes(*a) for a in parts_args]
    return summarise(parts, card, seed, len(parts_args))


def _ray_if_running():
    """Ray, where it is imported and initialised (evaluating never imports it)."""
    import sys

    ray = sys.modules.get("ray")
    return ray if ray is not None and ray.is_initialized() else None


def summarise(parts, card, seed: int | None = None, workers: int = 1) -> EvalResult:
    """An EvalResult from the workers' (returns, wins, lengths), in worker order."""
    returns = [r for part in parts for r in part[0]]
    lengths = [x for part in parts for x in part[2]]
    wins = None if any(p[1] is None for p in parts) else [w for p in parts for w in p[1]]
    r = np.asarray(returns)
    scores = None
    if card is not None and card.normalised_score(0.0) is not None:
        scores = np.asarray([card.normalised_score(x) for x in r])
    return EvalResult(
        episodes=len(r),
        return_mean=float(r.mean()),
        return_std=float(r.std()),
        score_mean=None if scores is None else float(scores.mean()),
        score_std=None if scores is None else float(scores.std()),
        returns=tuple(float(x) for x in r),
        **(
            {}
            if wins is None
            else {
                "win_rate": float(np.mean(wins)),
                "win_ci": binomial_ci(int(np.sum(wins)), len(wins)),
                "wins": tuple(bool(w) for w in wins),
            }
        ),
        lengths=tuple(int(x) for x in lengths),
        seed=seed,
        workers=workers,
    )
