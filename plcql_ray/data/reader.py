"""Dataset readers.

- ``read_dataset(path)``: a ``ray.data.Dataset`` over the shards (local paths or any
  pyarrow filesystem URI such as ``s3://bucket/prefix``). Tensor columns arrive as
  NumPy arrays of their full shape, e.g. ``obs`` as (batch, n, obs_max).
- ``load_arrays(path)`` / ``iter_batches(path, ...)``: the same data without Ray, as
  NumPy (or torch) batches, for tests, benchmarks and single-process training.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from plcql_ray import storage
from plcql_ray.data.schema import CARD_FILE, DatasetCard, DatasetError, columns_for, to_numpy
from plcql_ray.data.validate import read_card, validate_dataset


def _is_uri(path: str | Path) -> bool:
    return "://" in str(path)


def load_card(path: str | Path) -> DatasetCard:
    """Read and type-check ``card.json`` from a local directory or a filesystem URI."""
    if not _is_uri(path):
        return read_card(path)
    where = f"{str(path).rstrip('/')}/{CARD_FILE}"
    try:  # a missing bucket or key, said as such
        storage.require_file(where, "dataset card (not a dataset, or its upload never finished)")
    except storage.StorageError as e:
        raise DatasetError(str(e)) from None
    fs, root = pafs.FileSystem.from_uri(str(path))
    try:
        with fs.open_input_stream(f"{root.rstrip('/')}/{CARD_FILE}") as f:
            text = f.read().decode()
    except (FileNotFoundError, OSError) as e:
        raise DatasetError(f"{where}: cannot read ({e})") from None
    return DatasetCard.from_dict(json.loads(text), where)


def shard_paths(path: str | Path, card: DatasetCard) -> list[str]:
    base = str(path).rstrip("/")
    return [f"{base}/{s['file']}" for s in card.shards]


def read_dataset(
    path: str | Path,
    *,
    validate: bool = False,
    columns: list[str] | None = None,
    **read_parquet_kwargs: Any,
):
    """The dataset as a ``ray.data.Dataset`` (one read task per shard by default).

    ``validate=True`` runs the full local validation first (local paths only); the card
    is always checked. Extra keyword arguments go to ``ray.data.read_parquet``.
    """
    import ray.data

    card = validate_dataset(path) if validate and not _is_uri(path) else load_card(path)
    if not card.shards:
        raise DatasetError(f"{path}: dataset is empty (no shards in card.json)")
    # Ray 2.60's Parquet reader lists the files through a pool of footer-reader actors
    # (32 by default, RAY_DATA_PARQUET_FOOTER_NUM_ACTORS), one Python process each, started
    # at every read. The card already names every shard, so one actor per 10 shards is
    # enough. The variable is read when the read is planned, in this process, so it is
    # set for this call and restored; a value the user set is kept. (Ray Data's first
    # reader, use_datasource_v2 = False, does not fuse the read with the pre-learner's
    # map, which starves the map of CPUs when data tasks have one: not used.)
    key = "RAY_DATA_PARQUET_FOOTER_NUM_ACTORS"
    before = os.environ.get(key)
    if before is None:
        os.environ[key] = str(max(1, min(32, math.ceil(len(card.shards) / 10))))
    try:
        return ray.data.read_parquet(
            shard_paths(path, card), columns=columns, **read_parquet_kwargs
        )
    finally:
        if before is None:
            os.environ.pop(key, None)


def load_arrays(path: str | Path, columns: list[str] | None = None) -> dict[str, np.ndarray]:
    """Every row as NumPy arrays ``{column: (rows, *shape)}``, in shard order."""
    card = load_card(path)
    cols = [c for c in columns_for(card) if columns is None or c.name in columns]
    parts: dict[str, list[np.ndarray]] = {c.name: [] for c in cols}
    fs = None
    if _is_uri(path):
        fs, _ = pafs.FileSystem.from_uri(str(path))
    for p in shard_paths(path, card):
        if fs is not None:
            p = pafs.FileSystem.from_uri(p)[1]
        table = pq.read_table(p, columns=[c.name for c in cols], filesystem=fs)
        for c in cols:
            parts[c.name].append(to_numpy(table.column(c.name), c))
    return {k: np.concatenate(v) for k, v in parts.items()}


def iter_batches(
    path_or_arrays: str | Path | dict[str, np.ndarray],
    batch_size: int,
    *,
    shuffle: bool = True,
    seed: int = 0,
    drop_last: bool = False,
    epochs: int | None = 1,
    as_torch: bool = False,
) -> Iterator[dict[str, Any]]:
    """Batches ``{column: (batch, *shape)}``; shuffled by permutation per epoch.

    ``epochs=None`` repeats forever (sampling by permutation blocks, never
    ``choice(replace=False)`` per batch).
    """
    arrays = path_or_arrays if isinstance(path_or_arrays, dict) else load_arrays(path_or_arrays)
    n = len(next(iter(arrays.values())))
    rng = np.random.default_rng(seed)
    epoch = 0
    while epochs is None or epoch < epochs:
        order = rng.permutation(n) if shuffle else np.arange(n)
        stop = n - (n % batch_size) if drop_last else n
        for i in range(0, stop, batch_size):
            idx = order[i : i + batch_size]
            batch = {k: v[idx] for k, v in arrays.items()}
            if as_torch:
                import torch

                batch = {k: torch.from_numpy(v) for k, v in batch.items()}
            yield batch
        epoch += 1
