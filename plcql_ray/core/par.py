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


def spacql_masks(
    batch: int, n: int, generator: torch.Generator | None = None, device=None
) -> torch.Tensor:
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


def smoothed_target_actions(
    actions: torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    mask: torch.Tensor,
    sigma: float,
    clip: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """TD3 target-policy smoothing: a + clip(N(0, sigma), -clip, clip) * half-range, in bounds.

    actions (B, n, A); low/high/mask (n, A). Noise is relative to each dim's half-range.
    """
    if sigma <= 0:
        return actions
    noise = torch.randn(actions.shape, generator=generator, device=actions.device) * sigma
    noise = noise.clamp(-clip, clip) * 0.5 * (high - low)
    return torch.maximum(torch.minimum(actions + noise, high), low) * mask


def sample_categorical(
    logits: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Gumbel-max sample from (masked) logits (..., K) -> (...,) int64."""
    u = torch.rand(logits.shape, generator=generator, device=logits.device)
    g = -torch.log((-torch.log(u.clamp_min(1e-20))).clamp_min(1e-20))
    return (logits + g).argmax(dim=-1)


# ---- which agents: a Plackett-Luce draw over per-agent scores (``par_agents: scored``) ----
#
# Not in the paper (its future work). The PAR policy also scores each agent at s'; given
# k, the subset is the first k agents of a Plackett-Luce permutation of those scores,
# drawn by Gumbel-top-k (scores plus i.i.d. Gumbel noise, ranked). The action PPO sees is
# (k, the ordered first k agents) for k < n and k alone for k = n, where the set is
# certain: log pi = log pi(k | s') + [k < n] sum_{j<k} (s_{o_j} - logsumexp_{m>=j} s_{o_m}).


def scored_subset(
    k: torch.Tensor, scores: torch.Tensor, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The first ``k[b]`` agents of a Plackett-Luce permutation of ``scores`` (B, n).

    Returns (mask (B, n) bool with exactly k[b] True, order (B, n) int64: agent indices in
    draw order). Uniform scores give a uniformly random k-subset, as ``subset_mask``.
    """
    u = torch.rand(scores.shape, generator=generator, device=scores.device)
    gumbel = -torch.log((-torch.log(u.clamp_min(1e-20))).clamp_min(1e-20))
    order = (scores + gumbel).argsort(dim=1, descending=True)
    ranks = order.argsort(dim=1)
    return ranks < k.unsqueeze(1), order


def plackett_luce_terms(
    scores: torch.Tensor, order: torch.Tensor, k: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What the ordered draw's log-probability and its gradient share.

    scores (B, n); order (B, n) draw order; k (B,). Returns (s_sorted (B, n) the scores in
    draw order, lse (B, n) logsumexp of the scores not yet drawn at each step, counted
    (B, n) bool: the steps that count, j < k where k < n, none where k = n).
    """
    n = scores.shape[1]
    s_sorted = scores.gather(1, order)
    lse = torch.logcumsumexp(s_sorted.flip(1), dim=1).flip(1)
    steps = torch.arange(n, device=scores.device)
    counted = (steps[None, :] < k[:, None]) & (k < n)[:, None]
    return s_sorted, lse, counted


def plackett_luce_logp(scores: torch.Tensor, order: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """log P(the first k agents of ``order``, in that order | scores); 0 where k = n.
    scores (B, n); order (B, n); k (B,) -> (B,). Differentiable in ``scores``."""
    s_sorted, lse, counted = plackett_luce_terms(scores, order, k)
    return ((s_sorted - lse) * counted).sum(1)


def plackett_luce_logp_and_grad(
    scores: torch.Tensor, order: torch.Tensor, k: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``plackett_luce_logp`` (B,) and its gradient in the scores (B, n), in closed form
    from one pass over the shared terms (the written-out PPO step needs both per epoch).

    In draw order, position m is drawn at step m (if counted) and is a candidate at every
    counted step j <= m, so d/ds_m = [m counted] - sum_{j <= m, counted} exp(s_m - lse_j).
    """
    s_sorted, lse, counted = plackett_luce_terms(scores, order, k)
    logp = ((s_sorted - lse) * counted).sum(1)
    neg = (-lse).masked_fill(~counted, float("-inf"))
    log_c = torch.logcumsumexp(neg, dim=1)  # log sum_{j <= m, counted} exp(-lse_j)
    g_sorted = counted.to(scores.dtype) - torch.exp(s_sorted + log_c)
    return logp, torch.zeros_like(scores).scatter_(1, order, g_sorted)


def plackett_luce_grad(scores: torch.Tensor, order: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """d plackett_luce_logp / d scores in closed form, (B, n) in agent order."""
    return plackett_luce_logp_and_grad(scores, order, k)[1]
