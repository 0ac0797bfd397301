"""Joint-transition Parquet rows -> learner batches, and the Ray Data pipeline around it.

RLlib 2.60's stock ``OfflinePreLearner`` builds single-agent episodes and raises
``NotImplementedError`` for multi-agent data. Our rows are already joint transitions,
so the pre-learner only selects, casts and checks the columns a PLCQL update reads.
It never touches the module (RLlib's pipeline copy of the module is never re-synced;
all targets are computed in the Learner).
"""

from __future__ import annotations

from ray.rllib.offline.offline_data import OfflineData

from plcql_ray.data.prelearn import prelearn_batch
from plcql_ray.data.reader import load_card, read_dataset
from plcql_ray.data.values import Bounds
from plcql_ray.data.verify import read_failure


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
        # include_paths: the reader's "path" column names a bad row's shard
        try:
            data = read_dataset(self.path, num_cpus=config.data_num_cpus, include_paths=True)
        except Exception as e:  # a footer read while planning: name the shard
            bad = read_failure(e, self.path, self.card)
            if bad is None:
                raise
            raise bad from e
        self.data = data.map_batches(
            prelearn_batch,
            fn_kwargs={
                "discrete": self.card.discrete,
                "state_source": config.core_config().state_source or "env",
                "bounds": Bounds.from_card(self.card),
                "dataset": str(self.path),
            },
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
