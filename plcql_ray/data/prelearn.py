"""Dataset rows -> learner columns: the function Ray Data maps over the shards, and the
input statistics' moment sums.

Kept free of Ray and RLlib on purpose: every Ray Data worker that runs
``prelearn_batch`` imports this module to unpickle it, and a worker importing RLlib (14 s
on a loaded 2-core machine, against 3 s for this module) made a small dataset's read the
slowest part of a run's start-up.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# dataset column -> dtype the learner expects
LEARNER_COLUMNS_CONTINUOUS = {
    "state": np.float32, "obs": np.float32, "actions": np.float32, "reward": np.float32,
    "next_state": np.float32, "next_obs": np.float32, "next_actions": np.float32,
    "has_next_actions": np.bool_, "terminated": np.bool_,
}
# Legal-action masks travel as uint8: Ray Data cannot build bool tensor columns from the
# pre-learner's NumPy output; ``Batch.from_arrays`` casts them back to bool.
LEARNER_COLUMNS_DISCRETE = {
    **LEARNER_COLUMNS_CONTINUOUS, "actions": np.int64, "next_actions": np.int64,
    "legal_actions": np.uint8, "next_legal_actions": np.uint8,
}


def prelearn_batch(batch: dict[str, Any], discrete: bool,
                   state_source: str = "env") -> dict[str, np.ndarray]:
    """``map_batches`` function: NumPy batch of dataset rows -> learner columns.

    ``state_source="obs"``: the critic's state is the learning agents' observations
    concatenated (CFCQL's MPE state), derived here from the obs columns, no rebuild.
    """
    columns = LEARNER_COLUMNS_DISCRETE if discrete else LEARNER_COLUMNS_CONTINUOUS
    out = {}
    for name, dtype in columns.items():
        if name not in batch:
            raise KeyError(f"dataset batch has no column {name!r} (needed by the learner)")
        out[name] = np.ascontiguousarray(np.asarray(batch[name]), dtype=dtype)
    if state_source == "obs":
        for s, o in (("state", "obs"), ("next_state", "next_obs")):
            out[s] = np.ascontiguousarray(out[o].reshape(out[o].shape[0], -1))
    return out


def moment_sums(batches, keys: tuple[str, ...]) -> dict[str, list]:
    """Row count, sum and sum of squares per feature of ``keys`` over every row of
    ``batches`` (an iterable of column dicts), in float64: ``{key: [n, s1, s2]}``.
    Sums from disjoint parts of a dataset add up (``moments_from_sums``)."""
    acc: dict[str, list] = {}
    for b in batches:
        for k in keys:
            x = np.asarray(b[k], np.float64)
            s = acc.setdefault(k, [0, 0.0, 0.0])
            s[0] += x.shape[0]
            s[1] = s[1] + x.sum(0)
            s[2] = s[2] + np.square(x).sum(0)
    return acc


def moments_from_sums(parts: list[dict[str, list]]) -> dict[str, np.ndarray]:
    """Mean and (population) standard deviation per feature from the ``moment_sums`` of
    one or several disjoint parts: ``{key}_mean`` and ``{key}_std`` (float32) with the
    column's trailing shape."""
    total: dict[str, list] = {}
    for part in parts:
        for k, (n, s1, s2) in part.items():
            t = total.setdefault(k, [0, 0.0, 0.0])
            t[0], t[1], t[2] = t[0] + n, t[1] + s1, t[2] + s2
    if not total or any(n == 0 for n, _, _ in total.values()):
        raise ValueError("no rows to compute input statistics from")
    out = {}
    for k, (n, s1, s2) in total.items():
        mean = s1 / n
        out[f"{k}_mean"] = mean.astype(np.float32)
        out[f"{k}_std"] = np.sqrt(np.maximum(s2 / n - mean ** 2, 0.0)).astype(np.float32)
    return out


def moments(batches, keys: tuple[str, ...] = ("state", "obs")) -> dict[str, np.ndarray]:
    """Mean and (population) standard deviation per feature over every row of
    ``batches``, accumulated in float64 (``moment_sums`` then ``moments_from_sums``)."""
    return moments_from_sums([moment_sums(batches, keys)])
