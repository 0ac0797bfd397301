"""The learner's sampling and update path never moves tensors to the host.

On a GPU every such round-trip stalls the stream (and ``np.asarray`` of a CUDA tensor
fails outright, the bug that once stopped every GPU learner). CPU CI cannot run CUDA,
so this runs the path under a torch function mode that refuses every way a tensor
becomes a NumPy array or a Python number: the same class of bug fails here.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode

from plcql_ray.core.batch import Batch
from plcql_ray.core.buffer import DeviceBuffer, MetricSums
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

HOST = {
    torch.Tensor.numpy,
    torch.Tensor.__array__,
    torch.Tensor.item,
    torch.Tensor.tolist,
    torch.Tensor.__float__,
    torch.Tensor.__int__,
    torch.Tensor.__bool__,
    torch.Tensor.__index__,
    torch.Tensor.cpu,
}


class NoHostTransfers(TorchFunctionMode):
    """Refuses host transfers made by our code. torch.optim's own ``step.item()`` is
    allowed: Adam keeps its step counter on the host by design (no device sync)."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func in HOST:
            caller = sys._getframe(1)
            while caller is not None and caller.f_code.co_filename.endswith("overrides.py"):
                caller = caller.f_back
            where = caller.f_code.co_filename if caller is not None else ""
            if f"torch{os.sep}optim{os.sep}" not in where:
                raise AssertionError(f"host round-trip: Tensor.{func.__name__} in {where}")
        return func(*args, **(kwargs or {}))


def _arrays(spec: AgentSpec, N: int) -> dict[str, np.ndarray]:
    r = np.random.default_rng(0)
    n, O, S = spec.n_agents, spec.obs_dim, spec.state_dim
    d = {
        "state": r.normal(size=(N, S)),
        "obs": r.normal(size=(N, n, O)),
        "reward": r.normal(size=N),
        "next_state": r.normal(size=(N, S)),
        "next_obs": r.normal(size=(N, n, O)),
        "has_next_actions": r.random(N) > 0.05,
        "terminated": r.random(N) < 0.01,
    }
    if spec.discrete:
        d["actions"] = r.integers(0, 5, (N, n))
        d["next_actions"] = r.integers(0, 5, (N, n))
        d["legal_actions"] = np.ones((N, n, 5), np.uint8)
        d["next_legal_actions"] = np.ones((N, n, 5), np.uint8)
    else:
        d["actions"] = r.random((N, n, spec.act_dim))
        d["next_actions"] = r.random((N, n, spec.act_dim))
    return {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in d.items()}


@pytest.mark.parametrize("variant", ["plcql", "spacql", "cfcql"])
@pytest.mark.parametrize("discrete", [False, True], ids=["continuous", "discrete"])
def test_sampling_and_updates_stay_on_the_device(variant, discrete):
    spec = (
        AgentSpec.discrete_agents(3, 12, 4, 5)
        if discrete
        else AgentSpec.continuous(3, 12, 4, 2, low=0.0, high=1.0)
    )
    cfg = CoreConfig(
        variant=variant,
        critic_hidden=(16, 16),
        actor_hidden=(16,),
        par_hidden=(16,),
        ensemble_size=None if variant == "cfcql" else 3,
        policy_delay=2,
        cql_samples=4,
    )
    up = PLCQLUpdater(cfg, spec, seed=0)
    up.prepare(32)
    buf = DeviceBuffer(_arrays(spec, 200))
    sums = MetricSums()
    with NoHostTransfers():
        for _ in range(4):  # includes actor steps and target moves
            sums.add(up.update(buf.sample(32, up.gen)))
    means = sums.means()  # the one sync, outside the guard
    assert np.isfinite(means["losses/critic_td"]) and np.isfinite(means["losses/actor"])
    if variant == "spacql":  # its per-k weights and per-k uncertainty, not the k = n subset's
        w = [means[f"par/k_frac_{i}"] for i in (1, 2, 3)]
        assert sum(w) == pytest.approx(1.0, rel=1e-5) and min(w) > 0
        assert all(means[f"spacql/u_k{i}"] >= 0 for i in (1, 2, 3))
        assert "par/u_q" not in means  # NaN: undefined for SPaCQL, so never averaged in


def test_the_guard_catches_the_old_bug():
    """``np.asarray(tensor[:1])``, what ``Batch.from_arrays`` once did, is refused."""
    t = torch.zeros(4, 3)
    with NoHostTransfers(), pytest.raises(AssertionError, match="host round-trip"):
        np.asarray(t[:1])


def test_batch_from_tensors_keeps_device_and_dtypes():
    cols = {
        k: torch.as_tensor(v) for k, v in _arrays(AgentSpec.discrete_agents(3, 12, 4, 5), 8).items()
    }
    with NoHostTransfers():
        b = Batch.from_arrays(cols)
    assert b.actions.dtype == torch.int64 and b.legal.dtype == torch.bool
    cols = {k: torch.as_tensor(v) for k, v in _arrays(AgentSpec.continuous(3, 12, 4, 2), 8).items()}
    with NoHostTransfers():
        b = Batch.from_arrays(cols)
    assert b.actions.dtype == torch.float32 and b.has_next.dtype == torch.bool
