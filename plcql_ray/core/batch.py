"""A batch of joint transitions as tensors (the learner's view of dataset rows)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from plcql_ray.core.spec import AgentSpec


@dataclass(frozen=True)
class Batch:
    """A batch of joint transitions as tensors (see docs/dataset-format.md)."""

    state: torch.Tensor  # (B, S)
    obs: torch.Tensor  # (B, n, O)
    actions: torch.Tensor  # (B, n, A) float, or (B, n) int64 for discrete
    reward: torch.Tensor  # (B,)
    next_state: torch.Tensor  # (B, S)
    next_obs: torch.Tensor  # (B, n, O)
    next_actions: torch.Tensor  # like actions; logged a' (zeros where has_next is False)
    has_next: torch.Tensor  # (B,) bool
    terminated: torch.Tensor  # (B,) float 0/1
    legal: torch.Tensor | None = None  # (B, n, K) bool, discrete only
    next_legal: torch.Tensor | None = None  # (B, n, K) bool, discrete only

    @property
    def size(self) -> int:
        return self.reward.shape[0]

    @classmethod
    def from_arrays(cls, a: Mapping[str, Any], device: torch.device | str = "cpu") -> Batch:
        """From dataset columns (NumPy or torch), e.g. a Ray Data or ``iter_batches`` batch."""

        def t(name, dtype):
            x = a[name]
            x = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
            return x.to(device=device, dtype=dtype, non_blocking=True)

        x = a["actions"]  # dtype only: never move data to the host to learn it
        discrete = not (
            x.is_floating_point()
            if isinstance(x, torch.Tensor)
            else np.issubdtype(np.asarray(x).dtype, np.floating)
        )
        act_dtype = torch.int64 if discrete else torch.float32
        return cls(
            state=t("state", torch.float32),
            obs=t("obs", torch.float32),
            actions=t("actions", act_dtype),
            reward=t("reward", torch.float32),
            next_state=t("next_state", torch.float32),
            next_obs=t("next_obs", torch.float32),
            next_actions=t("next_actions", act_dtype),
            has_next=t("has_next_actions", torch.bool),
            terminated=t("terminated", torch.float32),
            legal=t("legal_actions", torch.bool) if "legal_actions" in a else None,
            next_legal=t("next_legal_actions", torch.bool) if "next_legal_actions" in a else None,
        )


def random_batch(
    spec: AgentSpec, B: int, device: torch.device | str = "cpu", seed: int | torch.Generator = 0
) -> Batch:
    """A batch of the right shapes and dtypes with random values (speed measurements)."""
    g = seed if isinstance(seed, torch.Generator) else torch.Generator().manual_seed(seed)
    n, O, S = spec.n_agents, spec.obs_dim, spec.state_dim

    def r(*shape):
        return torch.randn(*shape, generator=g)

    extra = {}
    if spec.discrete:
        K = spec.n_actions_max
        act = torch.randint(0, K, (B, n), generator=g)
        nxt = torch.randint(0, K, (B, n), generator=g)
        legal = torch.ones(B, n, K, dtype=torch.bool)
        extra = dict(legal=legal, next_legal=legal.clone())
    else:
        low, high, mask = spec.bounds()
        act = (low + torch.rand(B, n, spec.act_dim, generator=g) * (high - low)) * mask
        nxt = (low + torch.rand(B, n, spec.act_dim, generator=g) * (high - low)) * mask
    b = Batch(
        r(B, S),
        r(B, n, O),
        act,
        r(B),
        r(B, S),
        r(B, n, O),
        nxt,
        torch.rand(B, generator=g) > 0.04,
        (torch.rand(B, generator=g) < 0.01).float(),
        **extra,
    )
    return Batch(
        **{k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in b.__dict__.items()}
    )


def encode_actions(actions: torch.Tensor, spec: AgentSpec) -> torch.Tensor:
    """Actions as the critic sees them: (B, n, A) float; discrete -> one-hot (B, n, K)."""
    if spec.discrete:
        return torch.nn.functional.one_hot(actions, spec.n_actions_max).to(torch.float32)
    return actions
