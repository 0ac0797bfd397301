"""Joint-transition Parquet rows -> learner batches, and the Ray Data pipeline around it.

RLlib 2.60's stock ``OfflinePreLearner`` builds single-agent episodes and raises
``NotImplementedError`` for multi-agent data. Our rows are already joint transitions,
so the pre-learner only selects, casts and checks the columns a PLCQL update reads.
It never touches the module (RLlib's pipeline copy of the module is never re-synced;
all targets are computed in the Learner).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.offline.offline_data import OfflineData

from plcql_ray.data.reader import load_card, read_dataset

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


class PLCQLOfflineData(OfflineData):
    """Ray Data pipeline over a joint-transition dataset (local path or URI).

    Replaces RLlib's ``OfflineData``: reads the shards with ``read_parquet`` (one read
    task per shard, in parallel on every node), maps them through the pre-learner as
    plain tasks (no actor pool, so it cannot starve the learners of CPUs), and hands each
    learner its own split of the stream.
    """

    def __init__(self, config):  # noqa: D107 - RLlib constructs it with the config
        self.config = config
        self.path = config.dataset_path
        self.card = load_card(self.path)
        from ray.data import DataContext

        # rows arrive in shard order, so a learner's buffer (and a resumed run) is reproducible
        DataContext.get_current().execution_options.preserve_order = True
        self.data = read_dataset(
            self.path, num_cpus=config.data_num_cpus
        ).map_batches(
            prelearn_batch,
            fn_kwargs={"discrete": self.card.discrete,
                       "state_source": config.core_config().state_source or "env"},
            batch_format="numpy",
            num_cpus=config.data_num_cpus,
        )
        self.data_is_mapped = True
        # attributes RLlib's Algorithm.setup sets or reads
        self.locality_hints = None
        self.learner_handles = None
        self.module_spec = None
        self.spaces = None
        self.iter_batches_kwargs = {}
        self.map_batches_kwargs = {}
        self.materialize_mapped_data = False

    @property
    def stats_keys(self) -> tuple[str, ...]:
        """The columns input normalisation takes statistics of (after ``state_source``)."""
        return ("state", "obs") if self.card.discrete else ("state", "obs", "actions")

    def splits(self, n: int) -> list:
        """One ``DataIterator`` per learner (``n`` >= 1); each consumes its own rows."""
        if n <= 1:
            return [self.data.iterator()]
        return self.data.streaming_split(n, equal=True, locality_hints=self.locality_hints)

    def sample(self, *args, **kwargs):  # pragma: no cover - PLCQL uses splits()
        raise NotImplementedError("PLCQL feeds learners through PLCQLOfflineData.splits()")
