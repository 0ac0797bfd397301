"""Networks: vectorised Q ensemble, per-agent actors, PAR policy and value baseline.

Shapes use E = ensemble members, B = batch, n = agents, A = action width seen by the
critic (continuous dims, or one-hot width K for discrete), H = hidden width.

The critic's first layer is split into a state block ``w_s`` (S, H) and one action block
per agent ``w_a[i]`` (A, H). A joint action's first-layer pre-activation is
``s @ w_s + sum_i a_i @ w_a[i] + b``, so a *counterfactual* row in which only agent i's
action changes costs ``base - a_i @ w_a[i] + a_i' @ w_a[i]`` instead of a full
first-layer matmul over the concatenated input (the state half is shared by every
counterfactual sample of a transition). All members run in one batched matmul per layer.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from plcql_ray.core.config import CoreConfig
from plcql_ray.core.layers import MLP, InputNorm
from plcql_ray.core.par import sample_categorical
from plcql_ray.core.spec import AgentSpec


def _uniform_(t: torch.Tensor, fan_in: int) -> torch.Tensor:
    bound = 1.0 / math.sqrt(fan_in)
    with torch.no_grad():
        return t.uniform_(-bound, bound)


BN_EPS = 1e-5  # torch.nn.BatchNorm1d's


class BatchInputNorm(InputNorm):
    """``input_norm: batch`` for the actors: CFCQL's input BatchNorm1d. In training mode
    the statistics of the call's own rows (every leading dim), in eval mode the dataset
    buffers (in place of BatchNorm's running averages), then BatchNorm's learned scale
    and shift (``weight`` 1, ``bias`` 0 at first)."""

    def __init__(self, *shape: int):
        super().__init__(*shape)
        self.weight = nn.Parameter(torch.ones(*shape))
        self.bias = nn.Parameter(torch.zeros(*shape))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and x[..., 0, 0].numel() > 1:
            dims = tuple(range(x.dim() - self.mean.dim()))
            mean, sq = _moments(x, dims)
            x = (x - mean) * _inv_std(mean, sq)
        else:
            x = super().forward(x)
        return x * self.weight + self.bias


class NormStats(NamedTuple):
    """The critic input's normalisation for one call: state mean / inverse std (S,) and,
    for continuous actions, action mean / inverse std (n, A) (None: the fixed buffers)."""

    s_mean: torch.Tensor
    s_istd: torch.Tensor
    a_mean: torch.Tensor | None = None
    a_istd: torch.Tensor | None = None


def _inv_std(mean: torch.Tensor, sq: torch.Tensor) -> torch.Tensor:
    """1 / sqrt(biased variance + eps) from a column's mean and mean square (BatchNorm's)."""
    return torch.rsqrt((sq - mean * mean).clamp_min(0.0) + BN_EPS)


def _moments(x: torch.Tensor, dims: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.float()
    return x.mean(dims), (x * x).mean(dims)


# ``agent_contrib(fused=True)`` writes the first layer's action term elementwise up to this
# many action entries per agent (MPE 2-5, HalfCheetah 3); larger ones keep the matmul
FUSED_MAX_ACTION = 8


class EnsembleLinear(nn.Module):
    """G independent linear layers applied as one batched matmul: (G, R, i) -> (G, R, o)."""

    def __init__(self, groups: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(_uniform_(torch.empty(groups, in_dim, out_dim), in_dim))
        self.bias = nn.Parameter(_uniform_(torch.empty(groups, 1, out_dim), in_dim))

    def forward(
        self, x: torch.Tensor, members: slice | None = None, detach: bool = False
    ) -> torch.Tensor:
        w, b = self.weight, self.bias
        if members is not None:
            w, b = w[members], b[members]
        if detach:
            w, b = w.detach(), b.detach()
        return torch.baddbmm(b, x, w)


class QEnsemble(nn.Module):
    """E centralised critics Q_j(s, a) with a split first layer (see module doc)."""

    def __init__(
        self,
        ensemble: int,
        state_dim: int,
        n_agents: int,
        act_dim: int,
        hidden: tuple[int, ...] = (64, 64),
        batch_norm: bool = False,
        continuous: bool = True,
    ):
        super().__init__()
        if not hidden:
            raise ValueError("critic needs at least one hidden layer")
        self.ensemble, self.n_agents, self.act_dim = ensemble, n_agents, act_dim
        self.state_norm = InputNorm(state_dim)
        # continuous actions: normalised by folding the map into the first layer (the
        # mean shift enters ``base`` once; the scale multiplies w_a), so counterfactual
        # candidates cost nothing extra; identity for one-hot discrete actions
        self.action_norm = InputNorm(n_agents, act_dim)
        # ``input_norm: batch`` (CFCQL's input BatchNorm1d in training mode): while
        # training, every call normalises the critic input with the statistics of the
        # rows *that call* evaluates (the data batch, the penalty's counterfactual rows,
        # the actor step's rows, the target's), computed here without materialising the
        # rows; gradients flow through the statistics as through BatchNorm's. In eval
        # mode (diagnostics) the dataset buffers above stand in for the running averages.
        # BatchNorm's learned scale and shift of every input column, shared by the members
        # (CFCQL's twin critic shares one BatchNorm); one-hot actions are not normalised.
        self.batch_stats = batch_norm
        self.batch_action_stats = continuous
        if batch_norm:
            self.bn_s_weight = nn.Parameter(torch.ones(state_dim))
            self.bn_s_bias = nn.Parameter(torch.zeros(state_dim))
            if continuous:
                self.bn_a_weight = nn.Parameter(torch.ones(n_agents, act_dim))
                self.bn_a_bias = nn.Parameter(torch.zeros(n_agents, act_dim))
        fan_in = state_dim + n_agents * act_dim
        h1 = hidden[0]
        self.w_s = nn.Parameter(_uniform_(torch.empty(ensemble, state_dim, h1), fan_in))
        self.w_a = nn.Parameter(_uniform_(torch.empty(ensemble, n_agents, act_dim, h1), fan_in))
        self.b1 = nn.Parameter(_uniform_(torch.empty(ensemble, 1, h1), fan_in))
        dims = [*hidden, 1]
        self.layers = nn.ModuleList(
            EnsembleLinear(ensemble, dims[i], dims[i + 1]) for i in range(len(dims) - 1)
        )

    def _p(self, p: torch.Tensor, members: slice | None, detach: bool) -> torch.Tensor:
        p = p if members is None else p[members]
        return p.detach() if detach else p

    # ---- normalisation -------------------------------------------------------------------
    @property
    def uses_batch_stats(self) -> bool:
        return self.batch_stats and self.training

    def _with_actions(self, s_mean, s_sq, a_mean=None, a_sq=None) -> NormStats:
        if a_mean is None or not self.batch_action_stats:
            return NormStats(s_mean, _inv_std(s_mean, s_sq))
        return NormStats(s_mean, _inv_std(s_mean, s_sq), a_mean, _inv_std(a_mean, a_sq))

    def stats_joint(self, s: torch.Tensor, a: torch.Tensor) -> NormStats:
        """Batch statistics of the rows (s, a): s (R, S), a (R, n, A)."""
        return self._with_actions(*_moments(s, (0,)), *_moments(a, (0,)))

    def stats_counterfactual(
        self, s: torch.Tensor, a: torch.Tensor, cand: torch.Tensor | None
    ) -> NormStats:
        """Batch statistics of ``counterfactual``'s n B X rows: agent j's column holds its
        candidates in block j (B X rows) and its logged action in the n - 1 others; the
        state is each transition's, repeated. ``cand=None``: one-hot, state only."""
        s_stats = _moments(s, (0,))
        if cand is None:
            return self._with_actions(*s_stats)
        n = cand.shape[0]
        c_mean, c_sq = _moments(cand, (1, 2))  # (n, A)
        d_mean, d_sq = _moments(a, (0,))  # (n, A)
        return self._with_actions(
            *s_stats, (c_mean + (n - 1) * d_mean) / n, (c_sq + (n - 1) * d_sq) / n
        )

    def stats_rows(
        self,
        s_rows: torch.Tensor,
        a_rows: torch.Tensor,
        cand: torch.Tensor | None,
        valid: torch.Tensor | None = None,
    ) -> NormStats:
        """Batch statistics of ``counterfactual_rows``' n R X rows (block i: agent i's
        rows, agent i replaced by its X candidates). ``valid`` (n, R): the rows that count
        (padding slots excluded); None: all."""
        n, R = s_rows.shape[:2]
        v = torch.ones(n, R, device=s_rows.device) if valid is None else valid.float()
        total = v.sum()

        def wmean(x: torch.Tensor, w: torch.Tensor, dims) -> tuple[torch.Tensor, torch.Tensor]:
            x = x.float()
            return (x * w).sum(dims), (x * x * w).sum(dims)

        s_sum, s_sq = wmean(s_rows, v[:, :, None], (0, 1))
        s_stats = (s_sum / total, s_sq / total)
        if cand is None:
            return self._with_actions(*s_stats)
        X = cand.shape[2]
        c_sum, c_sq = wmean(cand, v[:, :, None, None], (1, 2))  # (n, A): block j, column j
        d_sum, d_sq = wmean(a_rows, v[:, :, None, None], (1,))  # (n, n, A): block i, col j
        agents = torch.arange(n, device=a_rows.device)
        others = lambda d: d.sum(0) - d[agents, agents]  # noqa: E731  (blocks i != j)
        rows = X * total
        return self._with_actions(
            *s_stats, (c_sum + X * others(d_sum)) / rows, (c_sq + X * others(d_sq)) / rows
        )

    def _resolve(self, stats: NormStats | None, make) -> NormStats | None:
        if stats is not None or not self.uses_batch_stats:
            return stats
        return make()

    def _w_a(
        self, members: slice | None, detach: bool, stats: NormStats | None = None
    ) -> torch.Tensor:
        """Action weights with the action normalisation's scale folded in: (E', n, A, H)."""
        istd = self.action_norm.inv_std if stats is None or stats.a_istd is None else stats.a_istd
        if self._a_affine:
            istd = istd * self._p(self.bn_a_weight, None, detach)
        return self._p(self.w_a, members, detach) * istd[None, :, :, None]

    @property
    def _a_affine(self) -> bool:
        return self.batch_stats and self.batch_action_stats

    def state_block(
        self,
        s: torch.Tensor,
        members: slice | None = None,
        detach: bool = False,
        stats: NormStats | None = None,
    ) -> torch.Tensor:
        """The state's part of the first-layer pre-activation, bias included:
        s (B, S) -> (E', B, H). Every row of a transition shares it; ``base`` adds the
        joint action's part. An update computes it once for the TD step and the penalty
        (``hs`` below)."""
        w_s, b1 = self._p(self.w_s, members, detach), self._p(self.b1, members, detach)
        E = w_s.shape[0]
        if not self.batch_stats:
            s = self.state_norm(s) if stats is None else (s - stats.s_mean) * stats.s_istd
        else:
            # BatchNorm's scale (and the batch statistics' inverse std) folded into w_s and
            # its shift into the bias, as the action side's are: the gradient of the scale
            # then comes from the (S, H) weight gradient, where the row form
            # (s * gamma + beta) @ w_s needs an (E', B, S) input gradient for it
            gamma = self._p(self.bn_s_weight, None, detach)
            if stats is None:
                s = self.state_norm(s)
            else:
                s, gamma = s - stats.s_mean, gamma * stats.s_istd
            b1 = b1 + torch.einsum("s,esh->eh", self._p(self.bn_s_bias, None, detach), w_s)[:, None]
            w_s = w_s * gamma[None, :, None]
        return torch.baddbmm(b1, s.unsqueeze(0).expand(E, -1, -1), w_s)  # (E', B, H)

    def base(
        self,
        s: torch.Tensor | None,
        a: torch.Tensor,
        members: slice | None = None,
        detach: bool = False,
        stats: NormStats | None = None,
        hs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """First-layer pre-activation of the joint (s, a). s (B, S), a (B, n, A) -> (E', B, H).
        ``stats``: this call's normalisation (None: the fixed buffers). ``hs`` (E', B, H):
        ``state_block(s)`` computed already (then s is not read)."""
        if hs is None:
            hs = self.state_block(s, members, detach, stats)  # once per call
        return hs + self.action_block(a, members, detach, stats)

    def action_block(
        self,
        a: torch.Tensor,
        members: slice | None = None,
        detach: bool = False,
        stats: NormStats | None = None,
    ) -> torch.Tensor:
        """The joint action's part of the first-layer pre-activation: a (B, n, A) -> (E', B, H)."""
        w_a = self._w_a(members, detach, stats)
        a_mean = self.action_norm.mean if stats is None or stats.a_mean is None else stats.a_mean
        a = a - a_mean  # (B, n, A); the scale is in w_a
        E = w_a.shape[0]
        ha = a.reshape(1, a.shape[0], -1).expand(E, -1, -1).bmm(w_a.reshape(E, -1, w_a.shape[-1]))
        if self._a_affine:  # the action shift: sum_j beta_j w_a[j] (the scale is in w_a)
            ha = (
                ha
                + torch.einsum(
                    "na,enah->eh",
                    self._p(self.bn_a_bias, None, detach),
                    self._p(self.w_a, members, detach),
                )[:, None]
            )
        return ha

    def agent_contrib(
        self,
        a: torch.Tensor,
        members: slice | None = None,
        detach: bool = False,
        stats: NormStats | None = None,
        fused: bool = False,
    ) -> torch.Tensor:
        """Each agent's own first-layer term, agent-major. a (n, B, X, A) -> (E', n, B, X, H).

        One broadcast matmul over (member, agent) pairs; agent-major rows keep the
        candidates' gradient a plain batched matmul as well (no permute copies).
        ``fused`` (for ``torch.compile``): the same sum over the A action entries written
        elementwise, which the compiler fuses with the first layer's ReLU instead of
        running a matmul with inner dimension A (2 to 6 on MPE) and writing its output.
        """
        w_a = self._w_a(members, detach, stats)  # (E', n, A, H); shifts cancel in new - own
        n, B, X, A = a.shape
        if fused and A <= FUSED_MAX_ACTION:
            w = w_a[:, :, None, None]  # (E', n, 1, 1, A, H)
            out = a[None, ..., 0, None] * w[..., 0, :]
            for k in range(1, A):
                out = out + a[None, ..., k, None] * w[..., k, :]
            return out
        out = torch.matmul(a.reshape(1, n, B * X, A), w_a)  # (E', n, B*X, H)
        return out.view(out.shape[0], n, B, X, out.shape[-1])

    def head(
        self,
        h1: torch.Tensor,
        members: slice | None = None,
        detach: bool = False,
        fused: bool = False,
    ) -> torch.Tensor:
        """ReLU and the remaining layers. h1 (E', *mid, H) -> Q (E', *mid).

        The output layer (one unit) runs as a product and a sum over the hidden units: a
        batched matmul with one output column runs as a slow matrix-vector product, and the
        compiler fuses the product with the ReLU before it. ``fused`` (for
        ``torch.compile``): a hidden layer's bias is added after its matmul, in the kernel
        the compiler fuses with the next ReLU, instead of being copied into the matmul's
        output first (``baddbmm``, the better form eagerly)."""
        E, mid = h1.shape[0], h1.shape[1:-1]
        x = h1.reshape(E, -1, h1.shape[-1])
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            w, b = self._p(layer.weight, members, detach), self._p(layer.bias, members, detach)
            if i == last and w.shape[-1] == 1:
                x = (F.relu(x) * w[:, None, :, 0]).sum(-1, keepdim=True) + b
            elif fused:
                x = torch.bmm(F.relu(x), w) + b
            else:
                x = torch.baddbmm(b, F.relu(x), w)
        return x.reshape(E, *mid)

    def forward(
        self,
        s: torch.Tensor,
        a: torch.Tensor,
        members: slice | None = None,
        detach: bool = False,
        stats: NormStats | None = None,
        hs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Q (E', B) of joint actions a (B, n, A); ``hs``: ``state_block(s)``, computed
        already with this call's statistics."""
        stats = self._resolve(stats, lambda: self.stats_joint(s, a))
        return self.head(self.base(s, a, members, detach, stats, hs), members, detach)

    def forward_actions(
        self, s: torch.Tensor, a: torch.Tensor, budget: int = 1 << 20
    ) -> torch.Tensor:
        """Q (E, G, B) of G joint actions per state: s (B, S), a (G, B, n, A). The state
        block is computed once per state, not once per joint action (SPaCQL's target
        evaluates n subsets of one next state). With batch statistics it normalises the
        G B rows as BatchNorm would: each state repeated G times, so the state columns'
        statistics are the states' own. ``budget``: activation entries per group of joint
        actions evaluated at once."""
        G, B = a.shape[:2]
        flat = a.reshape(G * B, *a.shape[2:])
        stats = self._resolve(
            None, lambda: self._with_actions(*_moments(s, (0,)), *_moments(flat, (0,)))
        )
        hs = self.state_block(s, stats=stats)  # (E, B, H)
        # a few joint actions at a time: each group's (E, g B, H) activations stay
        # cache-sized (about 4 MiB) instead of every group's at once (31 MB at E = 10,
        # n = 12, B = 1,024), which the CPU's elementwise passes spent their time on
        g = max(1, min(G, budget // max(1, hs.shape[0] * B * hs.shape[-1])))
        out = []
        for j in range(0, G, g):
            part = a[j : j + g]
            ha = self.action_block(part.reshape(-1, *a.shape[2:]), stats=stats)
            out.append(self.head(ha.view(ha.shape[0], part.shape[0], B, -1) + hs[:, None]))
        return out[0] if len(out) == 1 else torch.cat(out, dim=1)

    def counterfactual(
        self,
        s: torch.Tensor,
        a: torch.Tensor,
        cand: torch.Tensor,
        members: slice | None = None,
        detach: bool = False,
        stats: NormStats | None = None,
        fused: bool = False,
        hs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Q with agent i's action replaced by each candidate, all others from ``a``.

        s (B, S), a (B, n, A), cand (n, B, X, A) agent-major -> Q (E', n, B, X).
        ``fused``: the formulation for ``torch.compile`` (``agent_contrib``, ``head``).
        ``hs`` (E', B, H): ``state_block(s)`` computed already (s then only feeds the
        batch statistics, where they are not given).
        """
        stats = self._resolve(stats, lambda: self.stats_counterfactual(s, a, cand))
        base = self.base(s, a, members, detach, stats, hs)  # (E', B, H)
        a_t = a.transpose(0, 1).unsqueeze(2)  # (n, B, 1, A)
        own = self.agent_contrib(a_t, members, detach, stats)  # (E', n, B, 1, H)
        new = self.agent_contrib(cand, members, detach, stats, fused)  # (E', n, B, X, H)
        # the small terms combined first: one broadcast add over the candidates' rows, whose
        # backward is one sum over them (new - own + base would take a negation and two)
        return self.head(new + (base[:, None, :, None, :] - own), members, detach, fused)

    def counterfactual_rows(
        self,
        s_rows: torch.Tensor,
        a_rows: torch.Tensor,
        cand: torch.Tensor | None,
        members: slice | None = None,
        detach: bool = False,
        stats: NormStats | None = None,
        fused: bool = False,
        hs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Q with one agent replaced per row: the sampled estimators' rows, grouped by agent.

        Row (i, r) replaces agent i of the transition (s_rows[i, r], a_rows[i, r]) by each
        of its candidates ``cand[i, r]``, the other agents from ``a_rows``. s_rows (n, R, S),
        a_rows (n, R, n, A), cand (n, R, X, A) -> Q (E', n, R, X). ``cand=None`` (discrete,
        one-hot actions): every action of agent i, X = K. Agent i's rows meet only its own
        first-layer block (one batched matmul over agents, as ``counterfactual``), so the
        cost follows the number of rows (m B), not n B. ``hs`` (E', n, R, H): the rows'
        ``state_block`` computed already (s_rows then only feeds the batch statistics,
        where they are not given; it may be None when they are).
        """
        stats = self._resolve(stats, lambda: self.stats_rows(s_rows, a_rows, cand))
        n, R = a_rows.shape[:2]
        base = self.base(
            None if s_rows is None else s_rows.reshape(n * R, -1),
            a_rows.reshape(n * R, n, -1),
            members,
            detach,
            stats,
            None if hs is None else hs.reshape(hs.shape[0], n * R, -1),
        )
        base = base.view(base.shape[0], n, R, 1, base.shape[-1])  # (E', n, R, 1, H)
        agents = torch.arange(n, device=a_rows.device)
        a_own = a_rows[agents, :, agents]  # (n, R, A): agent i's own logged action
        own = self.agent_contrib(a_own.unsqueeze(2), members, detach, stats)  # (E', n, R, 1, H)
        if cand is None:  # one-hot candidates: the rows of w_a themselves
            new = self._p(self.w_a, members, detach)[:, :, None]  # (E', n, 1, K, H)
        else:
            new = self.agent_contrib(cand, members, detach, stats, fused)  # (E', n, R, X, H)
        return self.head(new + (base - own), members, detach, fused)  # as ``counterfactual``

    def counterfactual_onehot(
        self,
        s: torch.Tensor,
        a: torch.Tensor,
        members: slice | None = None,
        detach: bool = False,
        stats: NormStats | None = None,
        hs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Discrete: Q for every action of every agent (others from ``a``, one-hot).

        s (B, S), a (B, n, K) one-hot -> Q (E', n, B, K). A one-hot candidate's first-layer
        term is a row of ``w_a``, so the candidates need no matmul. ``hs``: as in
        ``counterfactual``.
        """
        stats = self._resolve(stats, lambda: self.stats_counterfactual(s, a, None))
        base = self.base(s, a, members, detach, stats, hs)  # (E', B, H)
        own = self.agent_contrib(
            a.transpose(0, 1).unsqueeze(2), members, detach, stats
        )  # (E', n, B, 1, H)
        w_a = self._p(self.w_a, members, detach)  # (E', n, K, H)
        return self.head(w_a[:, :, None] + (base[:, None, :, None, :] - own), members, detach)


class AgentMLP(nn.Module):
    """n per-agent MLPs run together (one batched matmul per layer), or one shared MLP
    with an agent-id one-hot appended to the input (for many agents).

    obs (B, n, O) -> (B, n, out).
    """

    def __init__(
        self,
        n_agents: int,
        in_dim: int,
        hidden: tuple[int, ...],
        out_dim: int,
        shared: bool = False,
        batch_norm: bool = False,
    ):
        super().__init__()
        self.n_agents, self.shared = n_agents, shared
        self.obs_norm = (BatchInputNorm if batch_norm else InputNorm)(n_agents, in_dim)
        groups = 1 if shared else n_agents
        dims = [in_dim + (n_agents if shared else 0), *hidden, out_dim]
        self.layers = nn.ModuleList(
            EnsembleLinear(groups, dims[i], dims[i + 1]) for i in range(len(dims) - 1)
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        B, n, _ = obs.shape
        obs = self.obs_norm(obs)
        if self.shared:
            ids = torch.eye(n, device=obs.device, dtype=obs.dtype).expand(B, n, n)
            x = torch.cat([obs, ids], dim=-1).reshape(1, B * n, -1)
        else:
            x = obs.transpose(0, 1)  # (n, B, O)
        for i, layer in enumerate(self.layers):
            x = layer(x if i == 0 else F.relu(x))
        if self.shared:
            return x.reshape(B, n, -1)
        return x.transpose(0, 1)


class ContinuousActors(nn.Module):
    """Deterministic tanh actors scaled to each agent's bounds; padded dims are 0."""

    def __init__(
        self,
        spec: AgentSpec,
        hidden: tuple[int, ...] = (64, 64),
        shared: bool = False,
        batch_norm: bool = False,
    ):
        super().__init__()
        self.net = AgentMLP(spec.n_agents, spec.obs_dim, hidden, spec.act_dim, shared, batch_norm)
        with torch.no_grad():  # output layer starts small, tanh unsaturated (CFCQL/DDPG)
            self.net.layers[-1].weight.uniform_(-3e-3, 3e-3)
        low, high, mask = spec.bounds()
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.register_buffer("mask", mask)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (B, n, O) -> (action (B, n, A) in bounds, pre-tanh output (B, n, A))."""
        pre = self.net(obs)
        act = self.low + 0.5 * (torch.tanh(pre) + 1.0) * (self.high - self.low)
        return act * self.mask, pre * self.mask


def masked_logits(logits: torch.Tensor, legal: torch.Tensor | None) -> torch.Tensor:
    """Illegal actions -> -inf. Rows with no legal action are left unmasked (never NaN)."""
    if legal is None:
        return logits
    any_legal = legal.any(dim=-1, keepdim=True)
    legal = legal | ~any_legal
    return logits.masked_fill(~legal, float("-inf"))


class DiscreteActors(nn.Module):
    """Categorical actors over each agent's legal actions."""

    def __init__(
        self,
        spec: AgentSpec,
        hidden: tuple[int, ...] = (64, 64),
        shared: bool = False,
        batch_norm: bool = False,
    ):
        super().__init__()
        K = spec.n_actions_max
        self.net = AgentMLP(spec.n_agents, spec.obs_dim, hidden, K, shared, batch_norm)
        valid = torch.zeros(spec.n_agents, K, dtype=torch.bool)
        for i, k in enumerate(spec.num_actions):
            valid[i, :k] = True
        self.register_buffer("valid", valid)

    def forward(self, obs: torch.Tensor, legal: torch.Tensor | None = None) -> torch.Tensor:
        """Masked logits (B, n, K); padding actions beyond an agent's count are illegal."""
        legal = self.valid if legal is None else legal & self.valid
        return masked_logits(self.net(obs), legal.expand(obs.shape[0], -1, -1))


class PARPolicy(nn.Module):
    """pi_par(k | s'): softmax over k = 1..n (logit j is k = j + 1), and V_par(s').

    ``scored``: the policy network has n more outputs, one score per agent, from which the
    replaced subset is drawn (``par_agents: scored``, ``core.par.scored_subset``)."""

    def __init__(
        self,
        state_dim: int,
        n_agents: int,
        hidden: tuple[int, ...] = (64, 64),
        scored: bool = False,
        start_k1: float = 0.0,
    ):
        """``start_k1`` in [0, 1): pi_par's start puts that mass on k = 1 and spreads the
        rest evenly (0: close to uniform over k)."""
        super().__init__()
        self.n_agents, self.scored = n_agents, scored
        self.state_norm = InputNorm(state_dim)
        self.policy = MLP(state_dim, hidden, 2 * n_agents if scored else n_agents)
        self.value = MLP(state_dim, hidden, 1)
        with torch.no_grad():  # start close to uniform over k (or the k = 1 share asked)
            self.policy.net[-1].weight.mul_(0.01)
            self.policy.net[-1].bias.zero_()
            if start_k1 > 0 and n_agents > 1:
                self.policy.net[-1].bias[0] = math.log(start_k1 * (n_agents - 1) / (1 - start_k1))

    def logits(self, s: torch.Tensor, x: torch.Tensor | None = None) -> torch.Tensor:
        """Logits (B, n) of states s (B, S); ``x``: ``features(s)`` computed already."""
        out = self.policy(self.state_norm(s) if x is None else x)
        return out[:, : self.n_agents] if self.scored else out

    def logits_and_scores(
        self, s: torch.Tensor, x: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(logits over k (B, n), agent scores (B, n) or None) from one network pass."""
        out = self.policy(self.state_norm(s) if x is None else x)
        n = self.n_agents
        return (out[:, :n], out[:, n:]) if self.scored else (out, None)

    def v(self, s: torch.Tensor, x: torch.Tensor | None = None) -> torch.Tensor:
        return self.value(self.state_norm(s) if x is None else x).squeeze(-1)

    def features(self, s: torch.Tensor) -> torch.Tensor:
        """The normalised states both heads read (no parameters: compute once per batch)."""
        return self.state_norm(s)


class CoverageModel(nn.Module):
    """How far a joint input (s, a) lies from the dataset: random network distillation.

    A frozen, randomly initialised network ``g`` and a trained one ``f`` of the same shape
    map the normalised ``[s, a_1, ..., a_n]`` to ``features`` outputs; ``f`` is fitted to
    ``g`` on the dataset's (s, a) only (``error(s, a).mean()`` is its loss). Where the
    data is dense the two agree; away from it, where ``f`` never saw ``g``, they do not, so
    ``error`` grows with the joint action's distance from the data at that state, whatever
    the critic's ensemble does there (``bandit_reward: coverage-priced``,
    docs/par-testbed.md). ``g``'s weights are buffers: no optimiser touches them and they
    travel with every state dict.
    """

    def __init__(
        self,
        state_dim: int,
        n_agents: int,
        act_dim: int,
        hidden: tuple[int, ...] = (64, 64),
        features: int = 16,
    ):
        super().__init__()
        self.state_norm = InputNorm(state_dim)
        self.action_norm = InputNorm(n_agents, act_dim)
        in_dim = state_dim + n_agents * act_dim
        self.predictor = MLP(in_dim, hidden, features, activation=nn.ReLU)
        target = MLP(in_dim, hidden, features, activation=nn.ReLU)
        for mod in target.modules():  # parameters -> buffers: fixed, but saved and moved
            for name, p in list(mod.named_parameters(recurse=False)):
                delattr(mod, name)
                mod.register_buffer(name, p.detach().clone())
        self.target = target

    def _x(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.state_norm(s), self.action_norm(a).reshape(a.shape[0], -1)], -1)

    def error(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Squared distillation error per row (mean over the features): s (B, S),
        a (B, n, A) encoded as the critic reads it -> (B,)."""
        x = self._x(s, a)
        return (self.predictor(x) - self.target(x)).pow(2).mean(-1)


class PLCQLNetworks(nn.Module):
    """All networks of one learner (also what the RLModule wraps)."""

    def __init__(self, spec: AgentSpec, cfg: CoreConfig):
        super().__init__()
        self.spec = spec
        bn = cfg.input_norm == "batch"
        self.critic = QEnsemble(
            cfg.ensemble,
            spec.state_dim,
            spec.n_agents,
            spec.critic_action_dim,
            tuple(cfg.critic_hidden),
            batch_norm=bn,
            continuous=not spec.discrete,
        )
        actor_cls = DiscreteActors if spec.discrete else ContinuousActors
        self.actor = actor_cls(spec, tuple(cfg.actor_hidden), cfg.share_actor, batch_norm=bn)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.par = PARPolicy(
            spec.state_dim,
            spec.n_agents,
            tuple(cfg.par_hidden),
            scored=cfg.par_agents == "scored",
            start_k1=cfg.par_start_k1,
        )
        # built last, so the other networks' initialisation is the same with or without it
        self.coverage = (
            CoverageModel(
                spec.state_dim, spec.n_agents, spec.critic_action_dim, tuple(cfg.critic_hidden)
            )
            if cfg.uses_coverage_model
            else None
        )
        # a method's networks of its own (MAICQ's factorised critic), built after the rest
        self.method_nets = cfg.method.own_networks(spec, cfg)

    def set_input_stats(self, stats: Mapping[str, Any]) -> None:
        """Dataset statistics for the inputs (``input_norm: dataset``): ``state_mean`` /
        ``state_std`` (S,) for critic and PAR policy, ``obs_mean`` / ``obs_std`` (n, O)
        for the actors, and (continuous tasks, optional) ``actions_mean`` /
        ``actions_std`` (n, A) for the critic's action input, as CFCQL's input BatchNorm
        covers the whole critic input; targets get the same. Stored as buffers, so they
        travel with every state dict."""
        extra = [] if self.coverage is None else [self.coverage]
        for m in (self.critic, self.critic_target, self.par, *extra):
            m.state_norm.set(stats["state_mean"], stats["state_std"])
        for m in (self.actor, self.actor_target):
            m.net.obs_norm.set(stats["obs_mean"], stats["obs_std"])
        if "actions_mean" in stats and not self.spec.discrete:  # the critic's action input
            for m in (self.critic, self.critic_target, *extra):
                m.action_norm.set(stats["actions_mean"], stats["actions_std"])
        if self.method_nets is not None:
            self.method_nets.set_input_stats(stats)

    def input_stats(self) -> dict[str, torch.Tensor]:
        """The statistics in use (identity: mean 0, inv_std 1, until set)."""
        return {
            "state_mean": self.critic.state_norm.mean.clone(),
            "state_inv_std": self.critic.state_norm.inv_std.clone(),
            "obs_mean": self.actor.net.obs_norm.mean.clone(),
            "obs_inv_std": self.actor.net.obs_norm.inv_std.clone(),
            "actions_mean": self.critic.action_norm.mean.clone(),
            "actions_inv_std": self.critic.action_norm.inv_std.clone(),
        }

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, legal: torch.Tensor | None = None, explore: bool = False
    ) -> torch.Tensor:
        """Decentralised actions from each agent's own observation. obs (B, n, O).
        Acting normalises as in eval mode (the dataset's statistics), whatever the mode."""
        was = self.actor.training
        self.actor.eval()
        try:
            return self._act(obs, legal, explore)
        finally:
            self.actor.train(was)

    def _act(self, obs: torch.Tensor, legal: torch.Tensor | None, explore: bool) -> torch.Tensor:
        if self.spec.discrete:
            logits = self.actor(obs, legal)
            return sample_categorical(logits) if explore else logits.argmax(dim=-1)
        return self.actor(obs)[0]
