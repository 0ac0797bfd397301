"""A learner's data on its device, and per-iteration metrics that stay there.

``DeviceBuffer`` holds one learner's split of the dataset as tensors on the learner's
device and samples minibatches with the updater's generator (so a restored run draws
the same minibatches). ``MetricSums`` adds each update's metrics on the device and
reads them once per iteration: no host round-trip per update, which on a GPU would
stall the stream every step.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from plcql_ray.core.batch import Batch
from plcql_ray.core.results import CHECKED, NonFiniteError, UpdateResult


class DeviceBuffer:
    """Dataset columns (name -> (N, ...) array or tensor) kept on ``device``."""

    def __init__(
        self, arrays: Mapping[str, np.ndarray | torch.Tensor], device: torch.device | str = "cpu"
    ):
        self.device = torch.device(device)
        self.columns = {
            k: (v if isinstance(v, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(v))).to(
                self.device
            )
            for k, v in arrays.items()
        }
        if "reward" not in self.columns:
            raise ValueError("buffer needs a 'reward' column")
        self.size = int(self.columns["reward"].shape[0])

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """A minibatch drawn uniformly with replacement, entirely on the device."""
        idx = torch.randint(0, self.size, (batch_size,), generator=generator, device=self.device)
        return Batch.from_arrays(
            {k: v.index_select(0, idx) for k, v in self.columns.items()}, self.device
        )


class MetricSums:
    """Sums of every metric over an iteration's updates, skipping NaN (e.g. the actor loss
    of updates without an actor step), on the device until ``means()``."""

    def __init__(self):
        self.names: list[str] | None = None
        self.sums: torch.Tensor | None = None
        self.counts: torch.Tensor | None = None
        self.evals = 0
        # non-finite guard, on the device: which CHECKED quantity went bad, and first where
        self.bad: torch.Tensor | None = None
        self.first_bad: torch.Tensor | None = None

    def add(self, res: UpdateResult) -> None:
        v = res.metric_vector()
        ok = ~torch.isnan(v)
        if self.names is None:
            self.names = res.metric_names()
            self.sums, self.counts = torch.zeros_like(v), torch.zeros_like(v)
        self.sums += torch.where(ok, v, torch.zeros_like(v))
        self.counts += ok.to(v.dtype)
        self.evals = res.target.evals_per_transition
        bad = ~torch.isfinite(res.checked_vector())
        if self.bad is None:
            self.bad = torch.zeros_like(bad)
            self.first_bad = torch.full((), -1, dtype=torch.long, device=bad.device)
        fresh = bad.any() & (self.first_bad < 0)
        self.bad = torch.where(fresh, bad, self.bad)  # the first bad update's quantities
        self.first_bad = torch.where(
            fresh, torch.full_like(self.first_bad, res.update), self.first_bad
        )

    def check_finite(
        self, params_finite: torch.Tensor | None = None, last_update: int = -1
    ) -> None:
        """Raise ``NonFiniteError`` naming the first bad update and its quantities (or the
        parameters); call after ``means()`` or on its own (one host sync)."""
        if self.bad is None:
            return
        first = int(self.first_bad)
        if first >= 0:
            raise NonFiniteError(first + 1, [n for n, b in zip(CHECKED, self.bad.tolist()) if b])
        if params_finite is not None and not bool(params_finite):
            raise NonFiniteError(last_update, ["parameters"])

    def means(self) -> dict[str, float]:
        """name -> mean over the updates where it was defined (one host sync)."""
        if self.names is None:
            return {}
        sums, counts = self.sums.tolist(), self.counts.tolist()
        out = {k: s / c for k, s, c in zip(self.names, sums, counts) if c > 0}
        out["perf/target_evals_per_transition"] = float(self.evals)
        return out
