"""Ways a dataset goes bad after it was written, as a user meets them: an edited shard,
an interrupted copy, a lost or stray file, a converter that wrote bad values (and
checksums that match them), a card from a newer release. Each takes a dataset directory
and changes it in place; ``REFRESH`` re-records sizes and checksums, as a buggy
converter or a careless hand edit would."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from plcql_ray.data.schema import CARD_FILE, sha256_file

SHARD = "part-00001.parquet"  # the shard each damage touches


def _card(path: Path) -> dict:
    return json.loads((path / CARD_FILE).read_text())


def refresh_checksums(path: Path) -> None:
    """Record every shard's current size and SHA-256 in the card (drops the values'
    digest): what a converter that wrote bad values would have recorded."""
    card = _card(path)
    for s in card["shards"]:
        f = path / s["file"]
        s["bytes"], s["sha256"] = f.stat().st_size, sha256_file(f)
        s.pop("content_sha256", None)
    (path / CARD_FILE).write_text(json.dumps(card))


def _set_column(path: Path, name: str, fn) -> None:
    f = path / SHARD
    table = pq.read_table(f)
    meta = table.schema.metadata
    col = table.column(name).combine_chunks()
    values = col.to_numpy_ndarray() if hasattr(col, "to_numpy_ndarray") else col.to_numpy()
    values = fn(values.copy())
    i = table.schema.get_field_index(name)
    field = table.schema.field(name)
    if isinstance(field.type, pa.FixedShapeTensorType):
        arr = pa.FixedShapeTensorArray.from_numpy_ndarray(np.ascontiguousarray(values))
    else:
        arr = pa.array(values, field.type)
    table = table.set_column(i, field, arr).replace_schema_metadata(meta)
    pq.write_table(table, f)


def rewards_1000(path: Path) -> None:
    """Every reward of one shard set to 1000.0; the card untouched."""
    _set_column(path, "reward", lambda r: np.full_like(r, 1000.0))


def same_size_edit(path: Path) -> None:
    """One byte of a shard changed, its size kept (only the hash can tell)."""
    f = path / SHARD
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0xFF
    f.write_bytes(bytes(b))


def renamed_column(path: Path) -> None:
    """One shard's ``reward`` column renamed ``rewards``, the card's size and checksum
    made to match (a converter that wrote the wrong column name)."""
    f = path / SHARD
    table = pq.read_table(f)
    names = ["rewards" if n == "reward" else n for n in table.schema.names]
    pq.write_table(table.rename_columns(names).replace_schema_metadata(table.schema.metadata), f)
    refresh_checksums(path)


def truncated(path: Path) -> None:
    f = path / SHARD
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def missing(path: Path) -> None:
    (path / SHARD).unlink()


def extra(path: Path) -> None:
    shutil.copy(path / SHARD, path / "part-00099.parquet")


def nan_reward(path: Path, row: int = 3) -> None:
    def f(r):
        r[row] = np.nan
        return r

    _set_column(path, "reward", f)
    refresh_checksums(path)


def action_out_of_bounds(path: Path, row: int = 2) -> None:
    def f(a):
        a[row, 0, 0] = 7.5  # the card says [-1, 1]
        return a

    _set_column(path, "actions", f)
    refresh_checksums(path)


def truncated_checksummed(path: Path) -> None:
    """A truncated shard whose card was re-recorded: only the read can fail."""
    truncated(path)
    refresh_checksums(path)


def newer_format(path: Path) -> None:
    card = _card(path)
    card["format_version"] = 2
    card["a_field_of_version_2"] = True
    (path / CARD_FILE).write_text(json.dumps(card))


def copy_damaged(src: Path, dst: Path, damage) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    damage(dst)
    return dst
