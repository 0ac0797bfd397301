"""Verify a dataset's bytes against its card before anything trains on it.

``verify_dataset(path, mode)`` runs in the driver of every entry point (``train``,
``experiments run``, ``tune``) before a learner or an evaluation worker starts, for
local directories and object-store prefixes alike:

- ``full`` (the default): the card parses and has this package's format version; the
  directory holds exactly the shards the card names (none missing, none extra); each has
  the recorded size and SHA-256, hashed by streaming the file, and the format's columns
  with their types (its Parquet footer's schema).
- ``size``: the same without hashing: names, sizes, and each shard's Parquet footer
  (columns, and row count against the card), for datasets just validated or too large
  to hash often.
- ``none``: the card only.

Every failing shard is named on a line of its own with what was expected and what was
found; the error is a ``DatasetError`` (the entry points print it and exit 2).

Object stores: S3's ETag is an MD5 (or a hash of part hashes), not the SHA-256 the card
records, so shards there are streamed and hashed like local files.
"""

from __future__ import annotations

import hashlib
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from plcql_ray.data.reader import load_card
from plcql_ray.data.schema import CARD_FILE, DatasetCard, DatasetError

VERIFY_MODES = ("full", "size", "none")
_CHUNK = 4 << 20  # bytes per read while hashing


@dataclass(frozen=True)
class Verification:
    """What ``verify_dataset`` checked (recorded in a run's result.json)."""

    mode: str
    shards: int
    bytes: int
    seconds: float
    rows: bool = False  # every row's values were checked too

    def to_dict(self) -> dict[str, Any]:
        mb_s = self.bytes / 1e6 / self.seconds if self.seconds > 0 and self.bytes else None
        return {
            "mode": self.mode,
            "shards": self.shards,
            "bytes": self.bytes,
            "rows_checked": self.rows,
            "seconds": round(self.seconds, 3),
            "mb_per_s": None if mb_s is None else round(mb_s, 1),
        }


class _Files:
    """The dataset directory's ``*.parquet`` files, sizes and byte streams, local or on
    a pyarrow filesystem URI."""

    def __init__(self, path: str | Path):
        from plcql_ray import storage

        self.base = str(path).rstrip("/")
        self.remote = storage.is_uri(self.base)
        if self.remote:
            self.fs, self.root = storage.resolve(self.base)
            self.root = self.root.rstrip("/")

    def sizes(self) -> dict[str, int]:
        if self.remote:
            from plcql_ray import storage

            try:
                listed = storage.listing(self.base)
            except storage.StorageError as e:
                raise DatasetError(str(e)) from None
            return {k: v for k, v in listed.items() if "/" not in k and k.endswith(".parquet")}
        p = Path(self.base)
        return {
            f.name: f.stat().st_size for f in p.iterdir() if f.suffix == ".parquet" and f.is_file()
        }

    def open(self, name: str):
        if self.remote:
            return self.fs.open_input_stream(f"{self.root}/{name}")
        return open(Path(self.base) / name, "rb")

    def read_table(self, name: str):
        import pyarrow.parquet as pq

        if self.remote:
            with self.fs.open_input_file(f"{self.root}/{name}") as f:
                return pq.read_table(f)
        return pq.read_table(str(Path(self.base) / name))

    def footer(self, name: str):
        """The shard's Parquet metadata (row count and schema), read from its footer."""
        import pyarrow.parquet as pq

        if self.remote:
            with self.fs.open_input_file(f"{self.root}/{name}") as f:
                return pq.read_metadata(f)
        return pq.read_metadata(str(Path(self.base) / name))

    def footer_rows(self, name: str) -> int:
        return self.footer(name).num_rows


def schema_problem(found, card: DatasetCard) -> str | None:
    """How a shard's Arrow schema differs from the format's columns for ``card`` (None
    when it has every column, with its type, and no other)."""
    from plcql_ray.data.schema import arrow_schema

    want = arrow_schema(card)
    names, have = list(want.names), list(found.names)
    missing = [n for n in names if n not in have]
    extra = [n for n in have if n not in names]
    if missing or extra:
        return (
            "columns: "
            + "; ".join(
                ([f"missing {missing}"] if missing else [])
                + ([f"not in the format {extra}"] if extra else [])
            )
            + f" (the format's columns: {names})"
        )
    for n in names:
        if not found.field(n).type.equals(want.field(n).type):
            return f"column {n!r}: expected type {want.field(n).type}, found {found.field(n).type}"
    return None


def _sha256(files: _Files, name: str) -> str:
    h = hashlib.sha256()
    with files.open(name) as f:
        while block := f.read(_CHUNK):
            h.update(block)
    return h.hexdigest()


def _short(digest: str | None) -> str:
    return "none recorded" if not digest else f"{digest[:12]}..."


def verify_dataset(
    path: str | Path, mode: str = "full", card: DatasetCard | None = None, rows: bool = False
) -> Verification:
    """Check ``path``'s shards against its card (see the module docstring); return what
    was checked or raise ``DatasetError`` with one line per failing shard.

    ``rows``: also read every shard and check its values (``values.check_rows``), as
    the experiment runner and Tune do once per dataset before a grid's first trial (a
    training run checks them as its learners load the rows)."""
    if mode not in VERIFY_MODES:
        raise DatasetError(f"verify mode {mode!r}: expected one of {list(VERIFY_MODES)}")
    t0 = time.perf_counter()
    card = card or load_card(path)  # parses, checks the format version
    base = str(path).rstrip("/")
    if mode == "none":
        return Verification(mode, len(card.shards), 0, time.perf_counter() - t0)
    files = _Files(path)
    try:
        present = files.sizes()
    except OSError as e:
        raise DatasetError(f"{base}: cannot list the dataset's files ({e})") from None
    problems: list[str] = []
    listed = [s.get("file") for s in card.shards]
    for name in sorted(set(present) - set(listed)):
        problems.append(
            f"{name}: extra shard: on disk ({present[name]} bytes) but not listed in {CARD_FILE}"
        )
    total = 0
    for s in card.shards:
        name = s.get("file")
        if name not in present:
            problems.append(
                f"{name}: missing: listed in {CARD_FILE} ({s.get('bytes', '?')} bytes), not found"
            )
            continue
        size = present[name]
        want = s.get("bytes")
        if want is not None and size != want:
            problems.append(
                f"{name}: size: expected {want} bytes, found {size} "
                "(truncated, partly synced or rewritten)"
            )
            continue
        try:
            if mode == "full":
                got = _sha256(files, name)
                total += size
                if got != s.get("sha256"):
                    problems.append(
                        f"{name}: sha256: expected {_short(s.get('sha256'))}, "
                        f"found {_short(got)} (contents changed)"
                    )
                    continue
            footer = files.footer(name)  # the columns, and (size mode) the row count
            if (why := schema_problem(footer.schema.to_arrow_schema(), card)) is not None:
                problems.append(f"{name}: {why}")
            elif mode == "size" and footer.num_rows != s.get("rows"):
                problems.append(
                    f"{name}: rows: expected {s.get('rows')}, Parquet footer says {footer.num_rows}"
                )
        except Exception as e:  # unreadable footer, I/O error, permission
            problems.append(f"{name}: unreadable: {_reason(e)}")
    if not problems and rows:
        bad = first_bad_row(path, card)
        if bad is not None:
            raise DatasetError(bad)
    if problems:
        raise DatasetError(
            f"{base}: dataset failed verification ({mode}; {len(problems)} problem"
            f"{'s' if len(problems) > 1 else ''}; expected what {CARD_FILE} records):\n"
            + "\n".join(f"  {base}/{p}" for p in problems)
        )
    return Verification(mode, len(card.shards), total, time.perf_counter() - t0, rows)


def _reason(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def first_unreadable(path: str | Path, card: DatasetCard) -> tuple[str, str] | None:
    """The first shard whose Parquet footer cannot be read, as ``(shard, reason)`` (None
    when every footer reads): names the file behind a read error raised deep inside Ray
    Data, which does not always say which file it was reading."""
    files = _Files(path)
    for s in card.shards:
        try:
            files.footer_rows(s["file"])
        except Exception as e:
            return f"{files.base}/{s['file']}", _reason(e)
    return None


def first_bad_row(path: str | Path, card: DatasetCard) -> str | None:
    """The first row that fails ``values.check_rows``, as one line naming its shard and
    row (None if every row passes): the scan behind a pre-learner error whose own
    message was lost."""
    from plcql_ray.data.schema import columns_for, to_numpy
    from plcql_ray.data.values import Bounds, check_rows

    files, bounds, cols = _Files(path), Bounds.from_card(card), columns_for(card)
    for s in card.shards:
        try:
            table = files.read_table(s["file"])
        except Exception as e:
            return f"{files.base}/{s['file']}: unreadable Parquet file ({_reason(e)})"
        bad = check_rows(
            {
                c.name: to_numpy(table.column(c.name), c)
                for c in cols
                if c.name in table.column_names
            },
            bounds,
        )
        if bad is not None:
            name, row, what = bad
            return f"{files.base}/{s['file']}: column {name!r}: {what} at row {row}"
    return None


def _chain(e: BaseException | None):
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        yield e
        e = getattr(e, "cause", None) or e.__cause__ or e.__context__


def read_failure(e: BaseException, path: str | Path, card: DatasetCard) -> DatasetError | None:
    """The dataset's fault behind ``e`` (raised while the learners read the data) as one
    ``DatasetError`` line, or None when ``e`` is not about the data: a ``DatasetError``
    from the pre-learner's row checks, or a Parquet or I/O error, named by the first
    shard whose footer does not read."""
    from plcql_ray.errors import in_chain, innermost

    own = innermost(e, DatasetError)
    if own is not None:
        return DatasetError(str(own.args[0]) if own.args else str(own))
    # Ray Data re-raises a map's error as a UserCodeException whose cause does not survive
    # the trip between processes; the worker's traceback text still holds its last line
    text = "\n".join(str(x) for x in _chain(e))
    found = re.search(r"DatasetError: ([^\n]+)", text)
    if found:
        return DatasetError(found.group(1).strip())
    if in_chain(e, lambda x: type(x).__name__ == "UserCodeException") is not None:
        bad = first_bad_row(path, card)  # the text was cut: find the row again
        if bad is not None:
            return DatasetError(bad)

    def arrow_or_io(x: BaseException) -> bool:
        return isinstance(x, OSError) or type(x).__module__.startswith("pyarrow")

    low = in_chain(e, arrow_or_io)
    if low is None:
        return None
    reason = _reason(low)
    unreadable = first_unreadable(path, card)
    if unreadable is not None:
        shard, why = unreadable
        return DatasetError(f"{shard}: unreadable Parquet file in dataset {path} ({why})")
    if type(low).__module__.startswith("pyarrow"):
        return DatasetError(f"{path}: reading the dataset failed: {reason}")
    return None  # an OS error elsewhere (a socket, a full disk): not the data's


def describe_verification(v: Verification) -> str:
    """One line for the run's log: what was checked and what it cost."""
    if v.mode == "none":
        return "none (the card only; shards not checked)"
    if v.mode == "size":
        return f"size ({v.shards} shards: names, sizes and Parquet footers, {v.seconds:.2f} s)"
    rate = v.to_dict()["mb_per_s"]
    return (
        f"full ({v.shards} shards, {v.bytes / 1e6:.1f} MB of SHA-256"
        + (" and every row's values" if v.rows else "")
        + f" in {v.seconds:.2f} s"
        + (f", {rate:g} MB/s" if rate and not v.rows else "")
        + ")"
    )


def verify_grid_datasets(paths, mode: str, log=print) -> None:
    """What the experiment runner and Tune do before a grid's first trial: each distinct
    dataset verified once, its rows included unless ``mode`` is none."""
    for path in sorted(set(paths)):
        v = verify_dataset(path, mode, rows=mode != "none")
        log(f"dataset verified: {path}: {describe_verification(v)}")
