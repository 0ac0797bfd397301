"""Atomic, sharded dataset writer.

Episodes are buffered and written as whole episodes into ``part-00000.parquet``, ...
(an episode never spans two shards). Everything is written into a temporary sibling
directory; on ``close()`` the shards get the final card in their schema metadata,
``card.json`` is written, the result is validated, and only then is the directory
renamed into place. An interrupted or failed write leaves no directory at the target
path (the temporary one is removed; a crash can leave ``<out>.tmp-*`` which never has
a ``card.json`` at the final path and is ignored by readers).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import plcql_ray
from plcql_ray import storage
from plcql_ray.data.schema import (
    CARD_FILE,
    SHARD_PATTERN,
    DatasetCard,
    DatasetError,
    arrow_schema,
    columns_for,
    content_sha256,
    sha256_file,
    to_arrow_array,
    to_numpy,
)
from plcql_ray.data.validate import validate_dataset

# Per-episode arrays the caller provides (leading dim T); the writer adds the rest.
EPISODE_KEYS = (
    "state",
    "obs",
    "actions",
    "reward",
    "next_state",
    "next_obs",
    "terminated",
    "truncated",
)


def package_versions(extra: dict[str, str] | None = None) -> dict[str, str]:
    """Versions recorded in every card, so a dataset says what made it."""
    out = {}
    for p in ("numpy", "pyarrow", "torch"):
        with contextlib.suppress(PackageNotFoundError):
            out[p] = version(p)
    out.update(extra or {})
    return out


class DatasetWriter:
    """Write episodes into a new dataset directory, atomically.

    Use as a context manager; an exception inside the block discards everything.

    >>> with DatasetWriter(out, card) as w:          # doctest: +SKIP
    ...     w.add_episode(state=..., obs=..., actions=..., reward=..., next_state=...,
    ...                   next_obs=..., terminated=..., truncated=...)
    """

    def __init__(
        self,
        out: str | os.PathLike,
        card: DatasetCard,
        shard_rows: int = 100_000,
        overwrite: bool = False,
        compression: str = "zstd",
    ):
        self.card = card
        self.shard_rows = int(shard_rows)
        self.overwrite = overwrite
        self.compression = compression
        self.columns = columns_for(card)
        # object storage (s3://...): built in a local staging directory, uploaded on close
        self.remote: str | None = str(out).rstrip("/") if storage.is_uri(out) else None
        self._staging: Path | None = None
        if self.remote is not None:
            try:
                storage.require_bucket(self.remote)
                present = storage.listing(self.remote)
            except storage.StorageError as e:
                raise DatasetError(str(e)) from None
            if present and not overwrite:
                raise DatasetError(
                    f"{self.remote}: output location exists and is not empty "
                    f"({len(present)} files; pass overwrite=True / --overwrite to replace it)"
                )
            self._staging = Path(tempfile.mkdtemp(prefix="plcql-upload-"))
            out = self._staging / Path(self.remote.split("://", 1)[1]).name
        self.out = Path(out)
        if self.out.exists() and not overwrite and any(self.out.iterdir()):
            raise DatasetError(
                f"{self.out}: output directory exists and is not empty "
                f"(pass overwrite=True / --overwrite to replace it)"
            )
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = Path(tempfile.mkdtemp(prefix=f"{self.out.name}.tmp-", dir=self.out.parent))
        self._buffer: list[dict[str, np.ndarray]] = []
        self._buffer_rows = 0
        self._shards: list[dict] = []
        self._returns: list[float] = []
        self._wins: list[bool | None] = []
        self._next_episode = 0
        self._closed = False

    # ---- context manager ------------------------------------------------------------
    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # ---- writing ----------------------------------------------------------------------
    def add_episode(self, won: bool | None = None, **arrays: np.ndarray) -> int:
        """Add one episode; returns its ``episode_id``. ``won``: the episode's outcome on
        tasks that have one (SMAX); the card then records the win rate.

        Required keys: ``EPISODE_KEYS``; discrete tasks add ``legal_actions`` and
        ``next_legal_actions``; ``agent_rewards`` when the card says so. ``next_actions``
        and ``has_next_actions`` are derived (a' = the next row's actions; zeros and
        False on the last row).
        """
        if self._closed:
            raise RuntimeError("writer is closed")
        missing = [k for k in EPISODE_KEYS if k not in arrays]
        if missing:
            raise ValueError(f"add_episode: missing arrays {missing}")
        T = len(arrays["reward"])
        if T == 0:
            raise ValueError("add_episode: empty episode")
        ep = self._next_episode
        self._next_episode += 1
        actions = np.asarray(arrays["actions"])
        next_actions = np.zeros_like(actions)
        next_actions[:-1] = actions[1:]
        has_next = np.ones(T, np.bool_)
        has_next[-1] = False
        rows = dict(arrays)
        rows.update(
            episode_id=np.full(T, ep, np.int64),
            t=np.arange(T, dtype=np.int32),
            next_actions=next_actions,
            has_next_actions=has_next,
        )
        for col in self.columns:
            if col.name not in rows:
                raise ValueError(f"add_episode: missing array {col.name!r}")
            a = np.asarray(rows[col.name])
            if a.shape != (T, *col.shape):
                raise ValueError(
                    f"add_episode: {col.name!r} has shape {a.shape}, expected {(T, *col.shape)}"
                )
        self._buffer.append({c.name: rows[c.name] for c in self.columns})
        self._buffer_rows += T
        self._returns.append(float(np.sum(arrays["reward"], dtype=np.float64)))
        self._wins.append(won)
        if self._buffer_rows >= self.shard_rows:
            self._flush()
        return ep

    def _flush(self) -> None:
        if not self._buffer:
            return
        data = {
            c.name: to_arrow_array(c, np.concatenate([e[c.name] for e in self._buffer]))
            for c in self.columns
        }
        table = pa.table(data, schema=arrow_schema(self.card))
        name = SHARD_PATTERN.format(len(self._shards))
        pq.write_table(table, self._tmp / name, compression=self.compression)
        self._shards.append({"file": name, "rows": table.num_rows, "episodes": len(self._buffer)})
        self._buffer, self._buffer_rows = [], 0

    # ---- finishing ----------------------------------------------------------------------
    def close(self) -> DatasetCard:
        """Finalise: stamp the card into every shard, validate, rename into place."""
        if self._closed:
            return self.card
        try:
            self._flush()
            if not self._shards:
                raise DatasetError(f"{self.out}: no episodes were written (empty dataset)")
            r = np.asarray(self._returns)
            card = self.card
            card.episodes = len(r)
            card.transitions = int(sum(s["rows"] for s in self._shards))
            card.returns = {
                "mean": float(r.mean()),
                "std": float(r.std()),
                "min": float(r.min()),
                "max": float(r.max()),
            }
            if self._wins and all(w is not None for w in self._wins):
                card.returns["win_rate"] = float(np.mean(self._wins))  # of the behaviour
            card.generator = {
                "plcql_ray": plcql_ray.__version__,
                **card.generator,
                "packages": package_versions(card.generator.get("packages")),
            }
            schema = arrow_schema(card)
            for s in self._shards:
                path = self._tmp / s["file"]
                table = pq.read_table(path).replace_schema_metadata(schema.metadata)
                pq.write_table(table, path, compression=self.compression)
                s["bytes"] = path.stat().st_size
                s["sha256"] = sha256_file(path)
                s["content_sha256"] = content_sha256(
                    {c.name: to_numpy(table.column(c.name), c) for c in self.columns}, self.columns
                )
            card.shards = self._shards
            (self._tmp / CARD_FILE).write_text(card.to_json() + "\n")

            validate_dataset(self._tmp)
            if self.out.exists():
                trash = Path(tempfile.mkdtemp(prefix=f"{self.out.name}.old-", dir=self.out.parent))
                os.replace(self.out, trash / "old")
                os.replace(self._tmp, self.out)
                shutil.rmtree(trash, ignore_errors=True)
            else:
                os.replace(self._tmp, self.out)
            if self.remote is not None:
                self._upload()
                shutil.rmtree(self._staging, ignore_errors=True)
            self._closed = True
            return card
        except BaseException:
            self.abort()
            raise

    def _upload(self) -> None:
        """The validated local dataset to its remote location, ``card.json`` last (an
        overwritten dataset stops being one, card first, before the new shards go up)."""
        try:
            if storage.listing(self.remote):
                storage.delete_prefix(self.remote)
            storage.upload_dir(self.out, self.remote)
        except storage.StorageError as e:
            raise DatasetError(str(e)) from None

    def abort(self) -> None:
        """Discard everything written so far."""
        self._closed = True
        shutil.rmtree(self._tmp, ignore_errors=True)
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)
