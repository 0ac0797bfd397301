"""Aggregate statistics of results over seeds and tasks (rliable's definitions, NumPy).

rliable (Agarwal et al., 2021) is the reference for these definitions; its package does
not import with the pinned pandas/statsmodels here (``arch`` fails at import), so the
definitions are implemented here and tested against hand-computed values:

- **IQM**: the interquartile mean, the mean of the middle 50% of all runs' scores pooled
  over tasks (``scipy.stats.trim_mean`` with 25% cut at each end, as rliable does).
- **Stratified bootstrap**: each resample draws, for every task independently, as many
  runs as that task has, with replacement from that task's runs; the aggregate is
  recomputed on every resample, and the 95% confidence interval is the 2.5th and 97.5th
  percentiles of those values (rliable's percentile interval).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy import stats as _sps


def iqm(scores: np.ndarray | Sequence[float]) -> float:
    """Interquartile mean of all scores (pooled over every axis)."""
    x = np.asarray(scores, dtype=np.float64).ravel()
    if x.size == 0:
        return float("nan")
    return float(_sps.trim_mean(x, proportiontocut=0.25, axis=None))


def mean(scores) -> float:
    x = np.asarray(scores, dtype=np.float64).ravel()
    return float(x.mean()) if x.size else float("nan")


def stratified_bootstrap_ci(
    per_task: Sequence[Sequence[float]],
    aggregate: Callable[[np.ndarray], float] = iqm,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(point estimate, low, high) of ``aggregate`` over tasks' run scores.

    ``per_task``: one sequence of run scores (one per seed) per task; tasks may have
    different numbers of runs. Resamples runs within each task (stratified by task).
    """
    groups = [np.asarray(g, dtype=np.float64) for g in per_task if len(g)]
    if not groups:
        return float("nan"), float("nan"), float("nan")
    point = aggregate(np.concatenate(groups))
    rng = np.random.default_rng(seed)
    values = np.empty(reps)
    for r in range(reps):
        values[r] = aggregate(np.concatenate([g[rng.integers(0, len(g), len(g))] for g in groups]))
    a = (1.0 - confidence) / 2.0
    lo, hi = np.percentile(values, [100 * a, 100 * (1 - a)])
    return float(point), float(lo), float(hi)


def bootstrap_mean_ci(
    scores: Sequence[float], reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """(mean, low, high): the percentile bootstrap interval of one cell's mean over seeds
    (the stratified bootstrap with a single task)."""
    return stratified_bootstrap_ci(
        [scores], aggregate=mean, reps=reps, confidence=confidence, seed=seed
    )


MIN_CI_SEEDS = 5  # below this many seeds a cell's interval is the seeds' range


def seed_interval(
    scores: Sequence[float], reps: int = 2000, seed: int = 0
) -> tuple[float, float, float, str]:
    """(mean, low, high, what the interval is) of one cell over seeds: the 95% percentile
    bootstrap interval of the mean from ``MIN_CI_SEEDS`` seeds on ("95% CI"), else the
    seeds' own [min, max] ("range"). With 3 seeds the bootstrap's percentiles are the
    extreme seeds anyway; calling that a 95% interval would claim what 3 values cannot
    show."""
    x = [float(v) for v in scores]
    if not x:
        return float("nan"), float("nan"), float("nan"), "range"
    if len(x) < MIN_CI_SEEDS:
        return float(np.mean(x)), min(x), max(x), "range"
    m, lo, hi = bootstrap_mean_ci(x, reps=reps, seed=seed)
    return m, lo, hi, "95% CI"


def binomial_ci(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate (e.g. a win rate over episodes); the one
    evaluation reports with."""
    from plcql_ray.evaluation import binomial_ci as wilson

    return wilson(successes, trials, confidence)
