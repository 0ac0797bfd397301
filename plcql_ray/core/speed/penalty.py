"""The counterfactual penalty's counterfactual term (``core.penalty.counterfactual_term``)
and its gradient, forward and backward in cache-sized chunks (docs/performance.md).

``CounterfactualPenalty`` owns what the penalty needs for speed beyond the math: the
chunk layout, the critic state block shared with the TD step, the compiled and bf16
variants of one chunk's term, and their timing for the speed probe. The fast path
(``core.speed.path``) and the benchmark call it. The chunks' gradients add up to the
full batch's exactly, and the random draws are the plain term's.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterator
from typing import NamedTuple

import torch

from plcql_ray.core import losses
from plcql_ray.core.batch import Batch, encode_actions, random_batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import PLCQLNetworks
from plcql_ray.core.penalty import Bounds, candidates
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.speed.choice import separate_compile_cache


def sync(device: torch.device) -> None:
    """Wait for the device's queued kernels (timing on CUDA); nothing on CPU."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class PenaltyInputs(NamedTuple):
    """What the counterfactual penalty consumes, chunked along its row axis (``chunks``)."""

    s: torch.Tensor | None  # sampled with the shared state block and no batch stats: None
    a: torch.Tensor
    cand: torch.Tensor | None
    logd: torch.Tensor | float
    legal: torch.Tensor | None
    row_weights: torch.Tensor | None  # sampled rows' weights (n, R); None: the exact term
    chunk: int
    hs: torch.Tensor | None = None  # the batch's critic state block (E, B, H), shared
    idx: torch.Tensor | None = None  # sampled: row (i, r)'s transition (n, R)


class CounterfactualPenalty:
    """The penalty's engine for one learner's networks.

    ``gen`` is the updater's training generator (the candidates' draws come from it, in
    the update's order); ``cf_weights`` (n,) are the lambda_i."""

    def __init__(
        self,
        cfg: CoreConfig,
        spec: AgentSpec,
        nets: PLCQLNetworks,
        device: torch.device,
        gen: torch.Generator,
        cf_weights: torch.Tensor,
    ):
        self.cfg, self.spec, self.nets, self.device = cfg, spec, nets, device
        self.gen, self.cf_weights = gen, cf_weights
        self._fns: dict[tuple[str, bool], Callable[..., torch.Tensor]] = {}
        self.compile_s = 0.0  # seconds the first compiled call took
        self.box = None if spec.discrete else Bounds(*(x.to(device) for x in spec.bounds()))

    def state_block(self, b: Batch, a_enc: torch.Tensor):
        """The critic's state block for the batch's states, computed once for the TD step
        and every penalty row (the rows of a transition share its state): (the batch's
        statistics where ``input_norm: batch`` else None, hs, a leaf copy of hs that the
        TD loss and the penalty chunks read and accumulate their gradients in).

        With ``input_norm: batch`` the state columns are normalised with the batch's
        statistics: the penalty's rows repeat each transition's state the same number of
        times (n M' exact, m sampled), so their state statistics are the batch's."""
        critic = self.nets.critic
        stats = critic.stats_joint(b.state, a_enc) if critic.uses_batch_stats else None
        hs = critic.state_block(b.state, stats=stats)  # (E, B, H)
        return stats, hs, hs.detach().requires_grad_(True)

    def measure(self, batch_size: int, precision: str, compiled: bool, reps: int = 5) -> float:
        """Microseconds of penalty forward + backward per transition: the median of ``reps``
        chunks after two warm-ups (the first compiles, where ``compiled``). The chunks are
        sliced from a random batch of ``batch_size`` exactly as an update slices its batch,
        so the compiled kernels are the ones training reuses. Random inputs come from a
        private generator (the training RNG is untouched); the gradients are cleared."""
        g = torch.Generator(device=self.device)
        g.manual_seed(12345)
        b = random_batch(self.spec, batch_size, self.device, torch.Generator().manual_seed(1))
        a_enc = encode_actions(b.actions, self.spec)
        fn = self.fn(precision, compiled)
        _, _, hs = self.state_block(b, a_enc)  # as the update passes it
        inputs = self.inputs(b, a_enc, g, precision, hs)
        stats = self.stats(inputs)  # as the update passes them (one compilation)
        chunks = [
            (args, kwargs if stats is None else {**kwargs, "stats": stats})
            for args, kwargs, _ in self.chunks(inputs)
        ]
        per_chunk = batch_size / len(chunks)  # transitions a chunk stands for
        times = []
        for i in range(reps + 2):
            args, kwargs = chunks[i % len(chunks)]
            sync(self.device)
            t0 = time.perf_counter()
            fn(*args, **kwargs).backward()
            sync(self.device)
            dt = time.perf_counter() - t0
            if i == 0 and compiled and not self.compile_s:
                self.compile_s = dt
            if i >= 2:
                times.append(dt / per_chunk)
        self.nets.critic.zero_grad(set_to_none=True)
        return 1e6 * statistics.median(times)

    def chunk_size(self, B: int, precision: str = "float32") -> int:
        """Transitions per penalty chunk (exact term) at ``precision``."""
        if self.cfg.penalty_chunk:
            return self.cfg.penalty_chunk
        if self.device.type != "cpu":
            return B  # one large kernel per layer is best on accelerators
        # keep one chunk's hidden activations (E x rows x H) around 4 MiB, within the CPU's
        # caches (docs/performance.md); a power of two, so common batch sizes split into
        # equal chunks (one compiled shape)
        per_transition = self.cfg.ensemble * self.spec.n_agents * max(self.cfg.critic_hidden)
        per_transition *= self.samples_per_agent()
        budget = (1 << 21) if precision == "bfloat16" else (1 << 20)
        chunk = max(16, budget // max(per_transition, 1))
        return min(B, 1 << (chunk.bit_length() - 1))

    def samples_per_agent(self) -> int:
        if self.spec.discrete:
            return self.spec.n_actions_max
        mult = 3 if self.cfg.cql_sampling == "uniform+policy" else 1
        return self.cfg.cql_samples * (1 if self.cfg.penalty_form == "expectation" else mult)

    def candidates(
        self, b: Batch, gen: torch.Generator | None = None, idx: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | float]:
        """``core.penalty.candidates`` from the training generator (or ``gen``)."""
        return candidates(self.cfg, self.spec, self.nets, b, gen or self.gen, self.box, idx)

    def term(
        self,
        s: torch.Tensor,
        a: torch.Tensor,
        cand: torch.Tensor | None,
        logd: torch.Tensor | float,
        legal: torch.Tensor | None,
        row_weights: torch.Tensor | None = None,
        precision: str = "float32",
        stats=None,
        fused: bool = False,
        hs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """sum over members and rows of the chunk's counterfactual term (a scalar).

        Exact: s (b, S), a (b, n, A), cand (n, b, X, A). Sampled (``row_weights`` (n, r) given,
        the rows' weights lambda_i n / m, 0 on padding): s (n, r, S) and a (n, r, n, A)
        are agent i's rows (``AgentRows``), cand, logd and legal hold those rows.
        ``stats``: the whole call's batch normalisation (``input_norm: batch``), so that
        chunks see the statistics of every row, not their own. ``fused``: the critic's
        formulation for ``torch.compile`` (``QEnsemble.agent_contrib``/``head``). ``hs``:
        the rows' critic state block (``state_block``), s then None."""
        cfg, critic = self.cfg, self.nets.critic
        weights = self.cf_weights if row_weights is None else row_weights
        with torch.autocast(
            self.device.type, dtype=torch.bfloat16, enabled=precision == "bfloat16"
        ):
            if row_weights is not None:
                q = critic.counterfactual_rows(
                    s, a, cand, stats=stats, fused=fused, hs=hs
                )  # (E, n, r, X)
            elif self.spec.discrete:
                q = critic.counterfactual_onehot(s, a, stats=stats, hs=hs)  # (E, n, b, K)
            else:
                q = critic.counterfactual(s, a, cand, stats=stats, fused=fused, hs=hs)
        q = q.float()
        if self.spec.discrete:
            term = losses.cf_logsumexp_discrete(q, legal, weights, cfg.lse_temperature)
        elif cfg.penalty_form == "expectation":
            term = losses.cf_expectation(q, weights)
        else:
            term = losses.cf_logsumexp(q, logd, weights, cfg.lse_temperature)
        return term.sum()

    def has(self, precision: str, compiled: bool) -> bool:
        """Whether the chunk term in this setting was built (compiled: already compiled)."""
        return (precision, compiled) in self._fns

    def fn(self, precision: str, compiled: bool) -> Callable[..., torch.Tensor]:
        """The chunk penalty in ``precision``, compiled or eager (cached per setting)."""
        key = (precision, compiled)
        if key not in self._fns:

            def fn(s, a, cand, logd, legal, row_weights=None, stats=None, hs=None):
                return self.term(
                    s, a, cand, logd, legal, row_weights, precision, stats, fused=compiled, hs=hs
                )

            if compiled:
                separate_compile_cache()
            self._fns[key] = torch.compile(fn, dynamic=False) if compiled else fn
        return self._fns[key]

    def inputs(
        self,
        b: Batch,
        a_enc: torch.Tensor,
        gen: torch.Generator | None = None,
        precision: str = "float32",
        hs: torch.Tensor | None = None,
    ) -> PenaltyInputs:
        """The penalty's inputs with a leading row axis the chunks slice (dim 0 of s and a
        for the exact term, dim 1 of everything else). Exact: s (B, S), a (B, n, A),
        candidates (n, B, M', A), log densities, legal masks (n, B, K). Sampled (m agents
        per transition): agent-grouped rows (``losses.agent_rows``), s (n, R, S), a (n, R, n, A),
        the chosen agents' candidates (n, R, M', A) and row weights lambda_i n / m.
        ``hs``: the batch's critic state block (a leaf), which the chunks read in place of
        recomputing it from s (s then feeds only the batch statistics)."""
        cfg, B, n = self.cfg, b.size, self.spec.n_agents
        legal = b.legal.transpose(0, 1) if self.spec.discrete else None  # (n, B, K)
        m = cfg.sampled_agents("penalty_agents", n)
        if m is None:
            cand, logd = (None, 0.0) if self.spec.discrete else self.candidates(b, gen)
            return PenaltyInputs(
                b.state, a_enc, cand, logd, legal, None, self.chunk_size(B, precision), hs
            )
        slots, chunk = self.row_layout(B, m, precision)
        agent_rows = losses.agent_rows(n, m, B, gen or self.gen, self.device, slots=slots)
        agents = torch.arange(n, device=self.device)[:, None]
        idx = agent_rows.idx
        cand, logd = None, 0.0
        if not self.spec.discrete:
            # the chosen rows' candidates only, drawn for the rows before padding (so the
            # draws do not depend on the chunk layout); padding slots (weight 0) repeat
            # the first row's
            r0 = losses.agent_slots(n, m, B)
            cand, logd = self.candidates(b, gen, idx[:, :r0])
            if slots > r0:
                cand = torch.cat([cand, cand[:, :1].expand(-1, slots - r0, -1, -1)], 1)
                if not isinstance(logd, float):
                    logd = torch.cat([logd, logd[:, :1].expand(-1, slots - r0, -1)], 1)
        # the rows' states only where something reads them: the recomputed state block,
        # or the batch statistics (the shared block replaces them otherwise)
        s_rows = b.state[idx] if hs is None or self.nets.critic.uses_batch_stats else None
        return PenaltyInputs(
            s_rows,
            a_enc[idx],
            cand,
            logd,
            None if legal is None else legal[agents, idx],
            self.cf_weights[:, None] * agent_rows.weight,
            chunk,
            hs,
            idx,
        )

    def row_layout(self, B: int, m: int, precision: str = "float32") -> tuple[int, int]:
        """Slots R per agent and the chunk (in slots) for the sampled penalty: R the least
        multiple of equal chunks >= m ceil(B / n), so every chunk has one shape (one
        compilation) and the chunks stay cache-sized as the exact path's do."""
        R = losses.agent_slots(self.spec.n_agents, m, B)
        target = self.chunk_size(B, precision)  # >= R (one chunk) off the CPU path
        n_chunks = -(-R // target)
        chunk = -(-R // n_chunks)
        return chunk * n_chunks, chunk

    def chunks(self, p: PenaltyInputs) -> Iterator[tuple]:
        """The penalty's arguments chunk by chunk (exact: transitions; sampled: slots)."""
        total = p.a.shape[0] if p.row_weights is None else p.a.shape[1]
        for s0 in range(0, total, p.chunk):
            sl = slice(s0, min(total, s0 + p.chunk))
            if p.row_weights is None:
                s, a, w = p.s[sl], p.a[sl], {}
            else:
                s = None if p.s is None else p.s[:, sl]
                a, w = p.a[:, sl], {"row_weights": p.row_weights[:, sl]}
            if p.hs is not None:
                # each chunk reads its slice or gather of the shared state block as a leaf
                # of its own, whose gradient ``add_chunk_grad`` adds into the batch's: a
                # view of the batch's leaf would make every chunk's backward allocate,
                # zero-fill and add a batch-sized gradient (at paper shapes 32 chunks, a
                # tenth of the eager update)
                view = p.hs[:, sl] if p.idx is None else p.hs[:, p.idx[:, sl]]
                w["hs"] = view.detach().requires_grad_(True)
                s = None
            yield (
                (
                    s,
                    a,
                    None if p.cand is None else p.cand[:, sl],
                    p.logd if isinstance(p.logd, float) else p.logd[:, sl],
                    None if p.legal is None else p.legal[:, sl],
                ),
                w,
                sl,
            )

    @staticmethod
    def add_chunk_grad(p: PenaltyInputs, sl: slice, leaf: torch.Tensor | None) -> None:
        """Adds a chunk's state-block gradient (its leaf's, ``chunks``) into the batch's
        leaf ``p.hs``: a slice add (exact) or an index add over the rows' transitions
        (sampled; a transition's rows may repeat)."""
        if leaf is None or leaf.grad is None:
            return
        if p.hs.grad is None:
            p.hs.grad = torch.zeros_like(p.hs)
        g = p.hs.grad
        if p.idx is None:
            g[:, sl] += leaf.grad
        else:
            g.index_add_(
                1, p.idx[:, sl].reshape(-1), leaf.grad.reshape(g.shape[0], -1, g.shape[-1])
            )

    def stats(self, p: PenaltyInputs):
        """``input_norm: batch``: the statistics of all the penalty's rows (one call in
        CFCQL), computed before chunking; None otherwise."""
        critic = self.nets.critic
        if not critic.uses_batch_stats:
            return None
        with torch.no_grad():
            if p.row_weights is None:
                return critic.stats_counterfactual(p.s, p.a, p.cand)
            return critic.stats_rows(p.s, p.a, p.cand, valid=p.row_weights > 0)

    def backward(
        self,
        b: Batch,
        a_enc: torch.Tensor,
        precision: str,
        compiled: bool,
        gen: torch.Generator | None = None,
        hs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Backward of alpha * sum_j mean_b cf_term, in cache-sized chunks of the batch.

        The chunks' gradients add up to the full batch's exactly; returns the detached
        value sum_j mean_b cf_term (alpha not applied). ``hs``: the shared state block's
        leaf (``state_block``), which receives the state block's gradient.
        """
        cfg, B = self.cfg, b.size
        if cfg.effective_alpha == 0:
            return torch.zeros((), device=self.device)
        inputs = self.inputs(b, a_enc, gen, precision, hs=hs)
        fn = self.fn(precision, compiled)
        stats = self.stats(inputs)
        total = torch.zeros((), device=self.device)
        for args, kwargs, sl in self.chunks(inputs):
            if stats is not None:
                kwargs = {**kwargs, "stats": stats}
            part = fn(*args, **kwargs) / B
            (cfg.effective_alpha * part).backward()
            self.add_chunk_grad(inputs, sl, kwargs.get("hs"))
            total = total + part.detach()
        return total
