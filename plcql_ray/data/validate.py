"""Dataset validation: every check names the shard, the column and the problem.

``validate_dataset(path)`` returns the card when the dataset is sound and raises
``DatasetError`` with one line otherwise. The CLI (``python -m plcql_ray.data validate``)
prints that line and exits 2.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from plcql_ray.data.schema import (
    CARD_FILE,
    CARD_METADATA_KEY,
    Column,
    DatasetCard,
    DatasetError,
    columns_for,
    content_sha256,
    sha256_file,
    to_numpy,
)
from plcql_ray.data.values import Bounds, check_rows

_SHARD_RE = re.compile(r"part-\d{5}\.parquet")


def read_card(path: str | Path) -> DatasetCard:
    """Parse ``<path>/card.json`` (local paths) with clear errors."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such dataset directory")
    if not path.is_dir():
        raise DatasetError(f"{path}: expected a dataset directory, found a file")
    card_path = path / CARD_FILE
    if not card_path.exists():
        raise DatasetError(f"{card_path}: missing (not a dataset, or an unfinished write)")
    return DatasetCard.from_json(card_path.read_text(), where=str(card_path))


def validate_dataset(path: str | Path, check_checksums: bool = True) -> DatasetCard:
    """Check a dataset directory completely; return its card or raise ``DatasetError``."""

    path = Path(path)
    card = read_card(path)
    if card.transitions == 0 or card.episodes == 0 or not card.shards:
        raise DatasetError(f"{path / CARD_FILE}: dataset is empty (0 transitions)")

    listed = [s.get("file") for s in card.shards]
    present = sorted(p.name for p in path.iterdir() if p.suffix == ".parquet")
    extra = sorted(set(present) - set(listed))
    if extra:
        raise DatasetError(f"{path / extra[0]}: shard not listed in card.json")

    expected = columns_for(card)
    expected_meta = card.to_dict(with_shards=False)
    total_rows = 0
    meta_mismatch: str | None = None  # reported after the more specific count checks
    episodes: set[int] = set()
    returns: list[float] = []
    for s in card.shards:
        name = s.get("file")
        if not isinstance(name, str) or not _SHARD_RE.fullmatch(name):
            raise DatasetError(f"{path / CARD_FILE}: shard entry {s!r}: bad file name")
        shard = path / name
        where = str(shard)
        if not shard.exists():
            raise DatasetError(f"{where}: missing (listed in card.json)")
        if "bytes" in s and shard.stat().st_size != s["bytes"]:
            raise DatasetError(
                f"{where}: size: card says {s['bytes']} bytes, file has "
                f"{shard.stat().st_size} (truncated or rewritten)"
            )
        if check_checksums and sha256_file(shard) != s.get("sha256"):
            raise DatasetError(f"{where}: checksum mismatch (file changed or corrupt)")
        try:
            table = pq.read_table(shard)
        except (pa.ArrowInvalid, OSError) as e:
            raise DatasetError(f"{where}: unreadable Parquet file (truncated?): {e}") from None
        _check_schema(table.schema, expected, where)
        meta = (table.schema.metadata or {}).get(CARD_METADATA_KEY)
        if meta is None:
            raise DatasetError(f"{where}: schema metadata has no dataset card")
        if json.loads(meta) != expected_meta and meta_mismatch is None:
            meta_mismatch = f"{where}: card in schema metadata disagrees with card.json"
        if table.num_rows != s.get("rows"):
            raise DatasetError(
                f"{where}: card says {s.get('rows')} rows, file has {table.num_rows}"
            )
        if table.num_rows == 0:
            raise DatasetError(f"{where}: shard is empty")
        cols = {c.name: to_numpy(table.column(c.name), c) for c in expected}
        _check_values(cols, card, expected, where)
        shard_eps, shard_returns = _check_episodes(cols, card, where)
        if (
            check_checksums
            and "content_sha256" in s
            and content_sha256(cols, expected) != s["content_sha256"]
        ):
            raise DatasetError(
                f"{where}: content digest mismatch (values valid but not the "
                "ones card.json records: edited after writing?)"
            )
        dup = episodes & shard_eps
        if dup:
            raise DatasetError(f"{where}: column 'episode_id': episode {min(dup)} spans shards")
        if "episodes" in s and s["episodes"] != len(shard_eps):
            raise DatasetError(
                f"{where}: card says {s['episodes']} episodes, file has {len(shard_eps)}"
            )
        episodes |= shard_eps
        returns.extend(shard_returns)
        total_rows += table.num_rows

    card_path = path / CARD_FILE
    if total_rows != card.transitions:
        raise DatasetError(
            f"{card_path}: field 'transitions' is {card.transitions}, shards hold {total_rows} rows"
        )
    if len(episodes) != card.episodes:
        raise DatasetError(
            f"{card_path}: field 'episodes' is {card.episodes}, shards hold {len(episodes)}"
        )
    if card.returns:
        mean = float(np.mean(returns))
        if not np.isclose(mean, card.returns.get("mean", np.nan), rtol=1e-4, atol=1e-4):
            raise DatasetError(
                f"{card_path}: field 'returns.mean' is {card.returns.get('mean')}, "
                f"data gives {mean:.6g}"
            )
    if meta_mismatch:
        raise DatasetError(meta_mismatch)
    return card


def _fmt_type(t: pa.DataType) -> str:
    if isinstance(t, pa.FixedShapeTensorType):
        return f"tensor<{t.value_type}>{list(t.shape)}"
    return str(t)


def _check_schema(schema: pa.Schema, expected: list[Column], where: str) -> None:
    names = schema.names
    want = [c.name for c in expected]
    missing = [n for n in want if n not in names]
    if missing:
        raise DatasetError(f"{where}: missing column {missing[0]!r}")
    extra = [n for n in names if n not in want]
    if extra:
        raise DatasetError(f"{where}: unexpected column {extra[0]!r}")
    for c in expected:
        got = schema.field(c.name).type
        exp = c.arrow_type()
        if got != exp:
            if c.is_tensor and isinstance(got, pa.FixedShapeTensorType):
                if got.value_type != exp.value_type:
                    raise DatasetError(
                        f"{where}: column {c.name!r}: expected dtype {exp.value_type}, "
                        f"found {got.value_type}"
                    )
                raise DatasetError(
                    f"{where}: column {c.name!r}: expected shape {list(c.shape)}, "
                    f"found {list(got.shape)}"
                )
            raise DatasetError(
                f"{where}: column {c.name!r}: expected {_fmt_type(exp)}, found {_fmt_type(got)}"
            )


def _check_values(cols: dict[str, np.ndarray], card: DatasetCard, expected, where: str) -> None:
    bad = check_rows(cols, Bounds.from_card(card))
    if bad is not None:
        name, row, what = bad
        raise DatasetError(f"{where}: column {name!r}: {what} at row {row}")
    for name in ("obs", "next_obs"):
        for i, size in enumerate(card.obs_sizes):
            if size < card.obs_max and np.any(cols[name][:, i, size:] != 0):
                raise DatasetError(
                    f"{where}: column {name!r}: agent {i} has non-zero padding beyond "
                    f"its {size} observation entries"
                )


def _check_episodes(
    cols: dict[str, np.ndarray], card: DatasetCard, where: str
) -> tuple[set[int], list[float]]:
    ep, t = cols["episode_id"], cols["t"]
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    ends = np.r_[starts[1:], len(ep)]
    seen: set[int] = set()
    returns = []
    for a, b in zip(starts, ends):
        e = int(ep[a])
        if e in seen:
            raise DatasetError(f"{where}: column 'episode_id': episode {e} is not contiguous")
        seen.add(e)
        tt = t[a:b]
        if tt[0] != 0 or np.any(np.diff(tt) != 1):
            bad = a + (0 if tt[0] != 0 else int(np.flatnonzero(np.diff(tt) != 1)[0]) + 1)
            raise DatasetError(
                f"{where}: column 't': not consecutive from 0 in episode {e} (row {bad})"
            )
        if b - a > 1:
            same = np.all(cols["next_obs"][a : b - 1] == cols["obs"][a + 1 : b], axis=(1, 2))
            if not same.all():
                row = a + int(np.flatnonzero(~same)[0])
                raise DatasetError(
                    f"{where}: column 'next_obs': row {row} differs from the next row's 'obs' "
                    f"inside episode {e}"
                )
            eq = cols["next_actions"][a : b - 1] == cols["actions"][a + 1 : b]
            same = np.all(eq.reshape(b - a - 1, -1), axis=1)
            if not same.all():
                row = a + int(np.flatnonzero(~same)[0])
                raise DatasetError(
                    f"{where}: column 'next_actions': row {row} differs from the next row's "
                    f"'actions' inside episode {e}"
                )
        hn = cols["has_next_actions"][a:b]
        if not hn[:-1].all() or hn[-1]:
            raise DatasetError(
                f"{where}: column 'has_next_actions': expected True on every row but the last "
                f"of episode {e}"
            )
        term, trunc = cols["terminated"][a:b], cols["truncated"][a:b]
        if term[:-1].any() or trunc[:-1].any():
            raise DatasetError(
                f"{where}: column 'terminated'/'truncated': set before the last row of episode {e}"
            )
        if not (term[-1] or trunc[-1]):
            raise DatasetError(
                f"{where}: episode {e} ends without 'terminated' or 'truncated' (cut short?)"
            )
        returns.append(float(np.sum(cols["reward"][a:b], dtype=np.float64)))
    return seen, returns
