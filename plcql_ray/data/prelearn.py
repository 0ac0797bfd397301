"""Dataset rows -> learner columns: the function Ray Data maps over the shards, and the
input statistics' moment sums.

Kept free of Ray and RLlib on purpose: every Ray Data worker that runs
``prelearn_batch`` imports this module to unpickle it, and importing RLlib there made a
small dataset's read the slowest part of a run's start-up.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from plcql_ray.data.schema import DatasetError
from plcql_ray.data.values import Bounds, check_rows

# dataset column -> dtype the learner expects
LEARNER_COLUMNS_CONTINUOUS = {
    "state": np.float32,
    "obs": np.float32,
    "actions": np.float32,
    "reward": np.float32,
    "next_state": np.float32,
    "next_obs": np.float32,
    "next_actions": np.float32,
    "has_next_actions": np.bool_,
    "terminated": np.bool_,
}
# Legal-action masks travel as uint8: Ray Data cannot build bool tensor columns from the
# pre-learner's NumPy output; ``Batch.from_arrays`` casts them back to bool.
LEARNER_COLUMNS_DISCRETE = {
    **LEARNER_COLUMNS_CONTINUOUS,
    "actions": np.int64,
    "next_actions": np.int64,
    "legal_actions": np.uint8,
    "next_legal_actions": np.uint8,
}


def prelearn_batch(
    batch: dict[str, Any],
    discrete: bool,
    state_source: str = "env",
    bounds: Bounds | None = None,
    dataset: str | None = None,
) -> dict[str, np.ndarray]:
    """``map_batches`` function: NumPy batch of dataset rows -> learner columns.

    ``state_source="obs"``: the critic's state is the learning agents' observations
    concatenated (CFCQL's MPE state), derived here from the obs columns, no rebuild.
    ``bounds``: check every row's values first (``values.check_rows``); a bad one raises
    ``DatasetError`` naming the shard (from the reader's ``path`` column), its row,
    episode and step, and ``dataset``.
    """
    if bounds is not None:
        bad = check_rows(
            {k: v for k, v in batch.items() if isinstance(v, np.ndarray) and k != "path"}, bounds
        )
        if bad is not None:
            raise DatasetError(bad_row_message(batch, bad, dataset))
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


def bad_row_message(batch: dict[str, Any], bad: tuple[str, int, str], dataset: str | None) -> str:
    """One line for a bad value found in a batch: the shard and its row (found again in
    the shard by episode and step, since a batch does not know its offset)."""
    column, i, what = bad
    ep = int(batch["episode_id"][i]) if "episode_id" in batch else None
    t = int(batch["t"][i]) if "t" in batch else None
    shard, row = "?", None
    if "path" in batch:
        shard = str(batch["path"][i]).rstrip("/").rsplit("/", 1)[-1]
        if dataset is not None and ep is not None and t is not None:
            row = _row_in_shard(f"{str(dataset).rstrip('/')}/{shard}", ep, t)
    where = f"{str(dataset).rstrip('/')}/{shard}" if dataset else shard
    at = f"row {row}" if row is not None else "a row"
    return (
        f"{where}: column {column!r}: {what} at {at} (episode {ep}, t {t}); the "
        "dataset is bad, not the training: fix or rebuild it, then run "
        "`python -m plcql_ray.data validate` on it"
    )


def _row_in_shard(shard: str, episode: int, t: int) -> int | None:
    """The row of (episode, t) in ``shard``; None when the shard cannot be read here."""
    import pyarrow.parquet as pq

    try:
        if "://" in shard and not shard.startswith("file://"):
            from plcql_ray import storage

            fs, p = storage.resolve(shard)
            table = pq.read_table(p, columns=["episode_id", "t"], filesystem=fs)
        else:
            table = pq.read_table(shard, columns=["episode_id", "t"])
    except Exception:
        return None
    hit = np.flatnonzero(
        (table.column("episode_id").to_numpy() == episode) & (table.column("t").to_numpy() == t)
    )
    return int(hit[0]) if len(hit) else None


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
        out[f"{k}_std"] = np.sqrt(np.maximum(s2 / n - mean**2, 0.0)).astype(np.float32)
    return out


def moments(batches, keys: tuple[str, ...] = ("state", "obs")) -> dict[str, np.ndarray]:
    """Mean and (population) standard deviation per feature over every row of
    ``batches``, accumulated in float64 (``moment_sums`` then ``moments_from_sums``)."""
    return moments_from_sums([moment_sums(batches, keys)])
