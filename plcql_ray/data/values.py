"""Row values a dataset promises: finite floats, actions inside the card's bounds
(continuous) or its action counts and legal-action masks (discrete).

``check_rows`` is applied by ``validate`` to every shard and by the pre-learner to every
batch a learner reads, so a bad row is reported as the dataset's, by shard and row,
before a loss is computed from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plcql_ray.data.schema import DatasetCard


@dataclass(frozen=True)
class Bounds:
    """What a row's values must satisfy, from the card (picklable for Ray Data maps)."""

    discrete: bool
    low: np.ndarray | None = None  # (n, act_max) continuous action bounds, padding 0
    high: np.ndarray | None = None
    num_actions: np.ndarray | None = None  # (n,) discrete

    @classmethod
    def from_card(cls, card: DatasetCard) -> Bounds:
        if card.discrete:
            return cls(True, num_actions=np.asarray(card.num_actions))
        n = card.n_agents
        low = np.zeros((n, card.act_max), np.float32)
        high = np.zeros((n, card.act_max), np.float32)
        for i in range(n):
            low[i, : card.action_sizes[i]] = card.action_low[i]
            high[i, : card.action_sizes[i]] = card.action_high[i]
        return cls(False, low, high)


_TOL = 1e-5  # float32 rounding of bounds written from float64


def check_rows(cols: dict[str, np.ndarray], bounds: Bounds) -> tuple[str, int, str] | None:
    """The first bad value in ``cols`` (rows of dataset columns) as ``(column, row,
    what is wrong)``, or None. Checks every float column present for NaN/inf, actions
    against the card's bounds (continuous) or its action counts and legal masks
    (discrete)."""
    for name, x in cols.items():
        if x.dtype.kind == "f":
            bad = ~np.isfinite(x)
            if bad.any():
                return name, int(np.argwhere(bad)[0][0]), "NaN or inf"
    if bounds.discrete:
        k = bounds.num_actions[None, :]
        for name in ("legal_actions", "next_legal_actions"):
            if name in cols and np.any(cols[name] > 1):
                return (
                    name,
                    int(np.argwhere(cols[name] > 1)[0][0]),
                    "expected 0/1, found another value",
                )
        for name in ("actions", "next_actions"):
            if name not in cols:
                continue
            a = cols[name]
            out = (a < 0) | (a >= k)
            if out.any():
                return (name, int(np.argwhere(out)[0][0]), "action outside 0..num_actions-1")
        if "actions" in cols and "legal_actions" in cols:
            a = cols["actions"]
            ok = (
                np.take_along_axis(cols["legal_actions"], a[..., None].astype(np.int64), axis=2)[
                    ..., 0
                ]
                > 0
            )
            if not ok.all():
                return (
                    "actions",
                    int(np.argwhere(~ok)[0][0]),
                    "illegal action (not in legal_actions)",
                )
    else:
        for name in ("actions", "next_actions"):
            if name not in cols:
                continue
            a = cols[name]
            out = (a < bounds.low - _TOL) | (a > bounds.high + _TOL)
            if out.any():
                return (name, int(np.argwhere(out)[0][0]), "action outside the card's bounds")
    return None
