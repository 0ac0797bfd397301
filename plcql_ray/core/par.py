"""Partial action replacement (PAR): which agents' next actions the policy replaces.

PLCQL (Jin & Montana, "Learning Partial Action Replacement in Offline MARL", Alg. 1
lines 6-9): per transition draw k ~ pi_par(. | s'), a uniformly random subset c of
exactly k agents, and build a'(k): agents in c take the target policy's action, the
others keep the logged a'. SPaCQL draws one subset for every k = 1..n.
"""

from __future__ import annotations

import torch


def subset_mask(k: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """A uniformly random subset of exactly ``k[b]`` of ``n`` agents per row.

    k (B,) int in 1..n -> mask (B, n) bool with ``mask[b].sum() == k[b]``. Ranking i.i.d.
    uniform keys gives a uniformly random permutation; its first k entries are a
    uniformly random k-subset.
    """
    keys = torch.rand(k.shape[0], n, generator=generator, device=k.device)
    ranks = keys.argsort(dim=1).argsort(dim=1)
    return ranks < k.unsqueeze(1)


def spacql_masks(batch: int, n: int, generator: torch.Generator | None = None,
                 device=None) -> torch.Tensor:
    """SPaCQL: for every k = 1..n an independent random subset of size k. -> (n, B, n) bool."""
    keys = torch.rand(n, batch, n, generator=generator, device=device)
    ranks = keys.argsort(dim=2).argsort(dim=2)
    k = torch.arange(1, n + 1, device=device).view(n, 1, 1)
    return ranks < k


def force_full_replacement(mask: torch.Tensor, has_next: torch.Tensor) -> torch.Tensor:
    """Rows without a logged a' (an episode's last row) replace every agent. mask (..., B, n)."""
    return mask | ~has_next.unsqueeze(-1)


def replace_actions(logged: torch.Tensor, policy: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """a'(k): policy actions where ``mask``, logged a' elsewhere.

    logged, policy (B, n, A) or (B, n); mask (..., B, n) -> (..., B, n, A) or (..., B, n).
    """
    m = mask.unsqueeze(-1) if logged.dim() == 3 else mask
    return torch.where(m, policy, logged)


def smoothed_target_actions(actions: torch.Tensor, low: torch.Tensor, high: torch.Tensor,
                            mask: torch.Tensor, sigma: float, clip: float,
                            generator: torch.Generator | None = None) -> torch.Tensor:
    """TD3 target-policy smoothing: a + clip(N(0, sigma), -clip, clip) * half-range, in bounds.

    actions (B, n, A); low/high/mask (n, A). Noise is relative to each dim's half-range.
    """
    if sigma <= 0:
        return actions
    noise = torch.randn(actions.shape, generator=generator, device=actions.device) * sigma
    noise = noise.clamp(-clip, clip) * 0.5 * (high - low)
    return torch.maximum(torch.minimum(actions + noise, high), low) * mask


def sample_categorical(logits: torch.Tensor,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """Gumbel-max sample from (masked) logits (..., K) -> (...,) int64."""
    u = torch.rand(logits.shape, generator=generator, device=logits.device)
    g = -torch.log((-torch.log(u.clamp_min(1e-20))).clamp_min(1e-20))
    return (logits + g).argmax(dim=-1)
