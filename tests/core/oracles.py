"""Test oracles: the critic evaluated on the concatenated input through one full first
layer, independent of ``QEnsemble``'s split first layer and counterfactual forms."""

from __future__ import annotations

import torch
from torch.nn import functional as F

from plcql_ray.core.networks import NormStats, QEnsemble, _inv_std


def concatenated_forward(
    self: QEnsemble, s: torch.Tensor, a: torch.Tensor, stats: NormStats | None = None
) -> torch.Tensor:
    """Reference path: concatenated input, full first layer. (B, S), (B, n, A) -> (E, B).

    Same parameters, independent arithmetic.
    With batch statistics it normalises the concatenated rows it is given, as
    ``torch.nn.BatchNorm1d`` in training mode would.
    """
    E = self.ensemble
    w1 = torch.cat([self.w_s, self.w_a.reshape(E, -1, self.w_a.shape[-1])], dim=1)
    if stats is not None:
        xs = (s - stats.s_mean) * stats.s_istd
        xa = self.action_norm(a) if stats.a_mean is None else (a - stats.a_mean) * stats.a_istd
        x = torch.cat([xs, xa.reshape(a.shape[0], -1)], dim=1)
    elif self.uses_batch_stats:
        xs = s.float()
        xs = (xs - xs.mean(0)) * _inv_std(xs.mean(0), (xs * xs).mean(0))
        xa = a.reshape(a.shape[0], -1).float()
        if self.batch_action_stats:
            xa = (xa - xa.mean(0)) * _inv_std(xa.mean(0), (xa * xa).mean(0))
        else:
            xa = self.action_norm(a).reshape(a.shape[0], -1)
        x = torch.cat([xs, xa], dim=1)
    else:
        x = torch.cat([self.state_norm(s), self.action_norm(a).reshape(a.shape[0], -1)], dim=1)
    if self.batch_stats:  # BatchNorm's scale and shift
        g = [self.bn_s_weight] + (
            [self.bn_a_weight.reshape(-1)]
            if self._a_affine
            else [torch.ones_like(x[0, self.w_s.shape[1] :])]
        )
        bt = [self.bn_s_bias] + (
            [self.bn_a_bias.reshape(-1)]
            if self._a_affine
            else [torch.zeros_like(x[0, self.w_s.shape[1] :])]
        )
        x = x * torch.cat(g) + torch.cat(bt)
    h = torch.baddbmm(self.b1, x.unsqueeze(0).expand(E, -1, -1), w1)
    for layer in self.layers:
        h = layer(F.relu(h))
    return h.squeeze(-1)


def concatenated_counterfactual(
    self: QEnsemble,
    s: torch.Tensor,
    a: torch.Tensor,
    cand: torch.Tensor,
    stats: NormStats | None = None,
) -> torch.Tensor:
    """Reference for ``counterfactual``: materialise every joint input. -> (E, n, B, X)."""
    n, B, X, A = cand.shape
    joint = a[None, :, None].expand(n, B, X, n, A).clone()  # (n, B, X, n, A)
    idx = torch.arange(n)
    joint[idx, :, :, idx] = cand  # agent i's slot <- its candidates
    s_rep = s[None, :, None].expand(n, B, X, s.shape[-1]).reshape(-1, s.shape[-1])
    q = concatenated_forward(self, s_rep, joint.reshape(-1, n, A), stats)
    return q.reshape(self.ensemble, n, B, X)
