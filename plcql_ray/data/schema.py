"""The joint-transition dataset format: columns, Arrow types and the dataset card.

One Parquet row per joint timestep. Tensor columns use Arrow's canonical
fixed-shape tensor extension type (``arrow.fixed_shape_tensor``), so pyarrow, pandas,
Polars and Ray Data read them without project code. Heterogeneous agents are padded
to the largest observation/action size; each agent's true sizes are in the card.
See docs/dataset-format.md for the user-facing description.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any

import numpy as np
import pyarrow as pa

from plcql_ray.core.spec import AgentSizes

FORMAT_VERSION = 1
CARD_FILE = "card.json"
CARD_METADATA_KEY = b"plcql_ray.card"
SHARD_PATTERN = "part-{:05d}.parquet"


class DatasetError(ValueError):
    """A dataset (or its card) is not what the format promises. The message names where."""


@dataclass
class DatasetCard(AgentSizes):
    """Everything needed to interpret, check and normalise a dataset.

    ``shards`` (row counts and SHA-256 per file) lives in ``card.json`` only: a file
    cannot contain its own checksum, so the copy in each shard's schema metadata is the
    card without ``shards``.
    """

    task: str
    agent_ids: list[str]
    obs_sizes: list[int]
    action_kind: str  # "continuous" | "discrete"
    action_sizes: list[int]  # continuous: true dims per agent; discrete: 1 each
    state_size: int
    episode_length: int
    quality: str
    behaviour_policy: str
    action_low: list[list[float]] | None = None
    action_high: list[list[float]] | None = None
    num_actions: list[int] | None = None
    seed: int | None = None
    episodes: int = 0
    transitions: int = 0
    returns: dict[str, float] = field(default_factory=dict)  # mean/std/min/max
    reference_returns: dict[str, float | None] = field(
        default_factory=lambda: {"random": None, "expert": None}
    )
    reward: str = ""
    state: str = ""
    has_agent_rewards: bool = False
    env_settings: dict[str, Any] = field(default_factory=dict)
    generator: dict[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    shards: list[dict[str, Any]] = field(default_factory=list)

    @property
    def discrete(self) -> bool:
        return self.action_kind == "discrete"

    def normalised_score(self, episode_return: float) -> float | None:
        """100 (R - R_random) / (R_expert - R_random), or None without both references."""
        from plcql_ray.core.spec import normalised_score

        return normalised_score(
            episode_return,
            self.reference_returns.get("random"),
            self.reference_returns.get("expert"),
        )

    # ---- (de)serialisation ---------------------------------------------------------
    def to_dict(self, with_shards: bool = True) -> dict[str, Any]:
        d = asdict(self)
        if not with_shards:
            d.pop("shards")
        return d

    def to_json(self, with_shards: bool = True) -> str:
        return json.dumps(self.to_dict(with_shards), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = CARD_FILE) -> DatasetCard:
        """Parse and type-check a card; errors name ``where`` and the field."""
        if not isinstance(d, dict):
            raise DatasetError(f"{where}: expected a JSON object, found {type(d).__name__}")
        version = d.get("format_version", FORMAT_VERSION)
        if version != FORMAT_VERSION:  # first: a newer card may have fields we do not know
            newer = isinstance(version, int) and version > FORMAT_VERSION
            raise DatasetError(
                f"{where}: field 'format_version': expected {FORMAT_VERSION}, found "
                f"{version!r}"
                + ("; written by a newer plcql_ray: upgrade to read it" if newer else "")
            )
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise DatasetError(f"{where}: unknown field(s) {unknown}")
        required = [
            f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING
        ]
        for name in required:
            if name not in d:
                raise DatasetError(f"{where}: missing required field {name!r}")
        _check_type(d, "task", str, where)
        _check_list(d, "agent_ids", str, where)
        _check_list(d, "obs_sizes", int, where)
        _check_list(d, "action_sizes", int, where)
        _check_type(d, "state_size", int, where)
        _check_type(d, "episode_length", int, where)
        _check_type(d, "episodes", int, where)
        _check_type(d, "transitions", int, where)
        if d["action_kind"] not in ("continuous", "discrete"):
            raise DatasetError(
                f"{where}: field 'action_kind': expected 'continuous' or 'discrete', "
                f"found {d['action_kind']!r}"
            )
        n = len(d["agent_ids"])
        if n == 0:
            raise DatasetError(f"{where}: field 'agent_ids': expected at least one agent")
        for name in ("obs_sizes", "action_sizes"):
            if len(d[name]) != n:
                raise DatasetError(
                    f"{where}: field {name!r}: expected {n} entries (one per agent), "
                    f"found {len(d[name])}"
                )
            if any(x <= 0 for x in d[name]):
                raise DatasetError(f"{where}: field {name!r}: sizes must be positive")
        if d["action_kind"] == "continuous":
            for name in ("action_low", "action_high"):
                b = d.get(name)
                if (
                    not isinstance(b, list)
                    or len(b) != n
                    or any(
                        not isinstance(x, list) or len(x) != s for x, s in zip(b, d["action_sizes"])
                    )
                ):
                    raise DatasetError(
                        f"{where}: field {name!r}: expected one list of "
                        f"action_sizes[i] bounds per agent"
                    )
        else:
            _check_list(d, "num_actions", int, where)
            if len(d["num_actions"]) != n:
                raise DatasetError(
                    f"{where}: field 'num_actions': expected {n} entries, "
                    f"found {len(d['num_actions'])}"
                )
        return cls(**d)

    @classmethod
    def from_json(cls, text: str, where: str = CARD_FILE) -> DatasetCard:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise DatasetError(f"{where}: not valid JSON ({e})") from None
        return cls.from_dict(d, where)


def _check_type(d: dict, name: str, typ: type, where: str) -> None:
    v = d.get(name)
    if not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
        raise DatasetError(
            f"{where}: field {name!r}: expected {typ.__name__}, found {type(v).__name__}"
        )


def _check_list(d: dict, name: str, typ: type, where: str) -> None:
    v = d.get(name)
    if not isinstance(v, list) or not all(isinstance(x, typ) for x in v):
        raise DatasetError(f"{where}: field {name!r}: expected a list of {typ.__name__}")


# ---- columns -----------------------------------------------------------------------


@dataclass(frozen=True)
class Column:
    """One column: name, NumPy dtype and per-row shape (() for scalars)."""

    name: str
    dtype: np.dtype
    shape: tuple[int, ...]

    @property
    def is_tensor(self) -> bool:
        return len(self.shape) > 0

    def arrow_type(self) -> pa.DataType:
        base = pa.from_numpy_dtype(self.dtype)
        if not self.is_tensor:
            return base
        return pa.fixed_shape_tensor(base, list(self.shape))


def columns_for(card: DatasetCard) -> list[Column]:
    """The exact column list (order, dtypes, shapes) a dataset with this card has."""
    n, obs, s = card.n_agents, card.obs_max, card.state_size
    f32, i64, b = np.dtype(np.float32), np.dtype(np.int64), np.dtype(np.bool_)
    if card.discrete:
        act = Column("actions", i64, (n,))
        next_act = Column("next_actions", i64, (n,))
    else:
        act = Column("actions", f32, (n, card.act_max))
        next_act = Column("next_actions", f32, (n, card.act_max))
    cols = [
        Column("episode_id", i64, ()),
        Column("t", np.dtype(np.int32), ()),
        Column("state", f32, (s,)),
        Column("obs", f32, (n, obs)),
        act,
        Column("reward", f32, ()),
        Column("next_state", f32, (s,)),
        Column("next_obs", f32, (n, obs)),
        next_act,
        Column("has_next_actions", b, ()),
        Column("terminated", b, ()),
        Column("truncated", b, ()),
    ]
    if card.has_agent_rewards:
        cols.append(Column("agent_rewards", f32, (n,)))
    if card.discrete:
        # masks as uint8 0/1: Arrow's fixed-shape tensor type (and so Ray Data) has no
        # bool tensors
        k, u8 = card.num_actions_max, np.dtype(np.uint8)
        cols.append(Column("legal_actions", u8, (n, k)))
        cols.append(Column("next_legal_actions", u8, (n, k)))
    return cols


def arrow_schema(card: DatasetCard) -> pa.Schema:
    """Arrow schema with the card (without shards) in its metadata."""
    schema = pa.schema(
        [pa.field(c.name, c.arrow_type(), nullable=False) for c in columns_for(card)]
    )
    return schema.with_metadata({CARD_METADATA_KEY: card.to_json(with_shards=False).encode()})


def to_arrow_array(col: Column, values: np.ndarray) -> pa.Array:
    """NumPy (rows, *shape) -> Arrow array of the column's type (tensor extension if shaped)."""
    values = np.ascontiguousarray(values, dtype=col.dtype)
    if not col.is_tensor:
        return pa.array(values, type=col.arrow_type())
    return pa.FixedShapeTensorArray.from_numpy_ndarray(values)


def to_numpy(array: pa.Array | pa.ChunkedArray, col: Column) -> np.ndarray:
    """Arrow column -> NumPy (rows, *shape) of the column's dtype."""
    if isinstance(array, pa.ChunkedArray):
        array = array.combine_chunks() if array.num_chunks != 1 else array.chunk(0)
    if not col.is_tensor:
        return array.to_numpy(zero_copy_only=False)
    storage = array.storage if isinstance(array, pa.ExtensionArray) else array
    flat = storage.flatten().to_numpy(zero_copy_only=False)
    return flat.reshape((len(array), *col.shape))


def content_sha256(cols: dict[str, np.ndarray], columns: Sequence[Column]) -> str:
    """SHA-256 of a shard's decoded values: per column (in ``columns``' order) its name,
    little-endian dtype and shape, then its bytes. Independent of the Parquet encoding
    (pyarrow version, compression, page layout), so two builds with different file
    checksums can still be shown to hold the same numbers."""
    h = hashlib.sha256()
    for c in columns:  # every column is numeric or bool (columns_for)
        a = np.ascontiguousarray(cols[c.name], dtype=c.dtype.newbyteorder("<"))
        h.update(f"{c.name}|{a.dtype.str}|{a.shape}\n".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
