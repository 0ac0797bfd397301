"""One PLCQL update on a batch of tensors (Jin & Montana, Algorithm 1; ALGORITHM.md).

Reads top to bottom: (1) PAR target, (2) critic step with the counterfactual penalty,
(3) uncertainty-weighted bandit reward, (4) delayed actor step, (5) PPO epochs of the
PAR policy and its value baseline, (6) Polyak targets. Each optimiser touches only its
own parameters; targets are computed under ``no_grad``; actor and PAR losses read the
critic through detached weights.

Baselines share the path: ``fixed-k`` / ``k-n`` / ``cfcql`` replace k = const agents and
skip (5); ``spacql`` evaluates one subset per k = 1..n and weights by inverse uncertainty.
"""

from __future__ import annotations

import copy
import dataclasses
import statistics
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from plcql_ray.core import losses as L
from plcql_ray.core import par as P
from plcql_ray.core import speed as SPEED
from plcql_ray.core.batch import Batch, random_batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import PARPolicy, PLCQLNetworks
from plcql_ray.core.results import (
    ActorPhase,
    CriticPhase,
    ParPhase,
    TargetPhase,
    UpdateResult,
)
from plcql_ray.core.spec import AgentSpec

GradHook = Callable[[list[nn.Parameter]], None]


def par_ppo_update(par: PARPolicy, opt: torch.optim.Optimizer, context: torch.Tensor,
                   k: torch.Tensor, logp_old: torch.Tensor, r_par: torch.Tensor,
                   valid: torch.Tensor | None, cfg: CoreConfig,
                   step: Callable[[], None] | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """[PLCQL Alg. 1 l.19, 26-27] PPO on the contextual bandit over k, plus the value baseline.

    context (B, S) = s'; k (B,) in 1..n; logp_old (B,); r_par (B,) bandit reward; valid
    (B,) rows whose k was drawn from pi_par. No transitions, so no GAE or discounting:
    A = r_par - V_par(s'), normalised over the batch. Returns the last epoch's
    (policy loss, value loss, clip fraction), detached.
    """
    with torch.no_grad():
        x = par.features(context)  # normalised once, not twice per epoch
        adv = r_par - par.v(context, x)
        if cfg.normalize_advantage:
            adv = L.normalise_advantage(adv, valid)
    for _ in range(cfg.ppo_epochs):
        logits = par.logits(context, x)
        logp = torch.log_softmax(logits, -1).gather(1, (k - 1)[:, None])[:, 0]
        pg_loss, clip_frac = L.ppo_clip_loss(logp, logp_old, adv, cfg.ppo_clip, valid)
        v_loss = L.value_loss(par.v(context, x), r_par, valid)
        ent = L.masked_mean(L.categorical_entropy(logits), valid)
        opt.zero_grad(set_to_none=True)
        (pg_loss + v_loss - cfg.par_entropy * ent).backward()
        step() if step is not None else opt.step()
    return pg_loss.detach(), v_loss.detach(), clip_frac.detach()


class PenaltyInputs(NamedTuple):
    """What the counterfactual penalty consumes, chunked along its row axis (``_chunks``)."""

    s: torch.Tensor | None  # sampled with the shared state block and no batch stats: None
    a: torch.Tensor
    cand: torch.Tensor | None
    logd: torch.Tensor | float
    legal: torch.Tensor | None
    w_rows: torch.Tensor | None  # sampled rows' weights (n, R); None: the exact term
    chunk: int
    hs: torch.Tensor | None = None  # the batch's critic state block (E, B, H), shared
    idx: torch.Tensor | None = None  # sampled: row (i, r)'s transition (n, R)


class ParTarget(NamedTuple):
    """Output of the PAR-target phase."""

    k: torch.Tensor  # (B,) sampled (or fixed) subset size, n where no a' was logged
    logp_old: torch.Tensor | None  # (B,) log pi_par(k | s') at sampling time
    mask: torch.Tensor  # (B, n) agents replaced
    a_next: torch.Tensor  # (B, n, A) a'(k), encoded for the critic
    y: torch.Tensor  # (B,) TD target
    target_evals: int  # target-ensemble evaluations per transition
    spacql_w: torch.Tensor | None = None  # (B, n) SPaCQL's weights w_k
    spacql_u: torch.Tensor | None = None  # (n, B) SPaCQL's target uncertainty u_k


def make_optimizers(nets: PLCQLNetworks, cfg: CoreConfig
                    ) -> tuple[torch.optim.Optimizer, torch.optim.Optimizer, torch.optim.Optimizer]:
    """One Adam per network group: critic ensemble, actors, PAR policy + value.

    ``foreach=True``: one multi-tensor kernel per Adam step instead of a loop over the
    parameters (torch's default on CPU); measured at n = 12, B = 1024, E = 10 on the
    2-core machine, an update 121 -> 95 ms and the PAR policy's 4 PPO epochs 19 -> 13 ms.
    """
    return (torch.optim.Adam(nets.critic.parameters(), lr=cfg.critic_lr, foreach=True),
            torch.optim.Adam(nets.actor.parameters(), lr=cfg.actor_lr, foreach=True),
            torch.optim.Adam(nets.par.parameters(), lr=cfg.par_lr, foreach=True))


def _encode(actions: torch.Tensor, spec: AgentSpec) -> torch.Tensor:
    """Actions as the critic sees them: (B, n, A) float; discrete -> one-hot (B, n, K)."""
    if spec.discrete:
        return F.one_hot(actions, spec.n_actions_max).to(torch.float32)
    return actions


def clip_grad_norm_per_group(params: list[nn.Parameter], max_norm: float | None
                             ) -> torch.Tensor:
    """Clip each group's gradient norm separately; groups are the leading dimension every
    parameter shares (the n per-agent actors run as one batched module, so agent i owns
    slice i of each parameter; a shared actor has one group). Returns the largest group
    norm before clipping. Equals ``clip_grad_norm_`` on each agent's own network."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    sq = torch.stack([g.pow(2).reshape(g.shape[0], -1).sum(1) for g in grads]).sum(0)
    norms = sq.sqrt()  # (groups,)
    if max_norm is not None:
        coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
        for g in grads:
            g.mul_(coef.view(-1, *([1] * (g.dim() - 1))))
    return norms.max()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _polyak(target: nn.Module, online: nn.Module, tau: float) -> None:
    t = [p for p in target.parameters()]
    o = [p.detach() for p in online.parameters()]
    torch._foreach_lerp_(t, o, tau)


class PLCQLUpdater:
    """Owns networks, optimisers, RNG and counters; ``update(batch)`` runs one step.

    ``grad_hook(params)`` is called after each backward pass and before the optimiser
    step: data-parallel learners pass an all-reduce there (core stays Ray-free).
    """

    def __init__(self, cfg: CoreConfig, spec: AgentSpec, device: torch.device | str = "cpu",
                 seed: int = 0, grad_hook: GradHook | None = None, reference: bool = False,
                 nets: PLCQLNetworks | None = None,
                 optimizers: tuple[torch.optim.Optimizer, ...] | None = None):
        """``nets``/``optimizers`` (critic, actor, par) may come from outside, e.g. an
        RLlib RLModule and the optimizers its Learner registered."""
        self.cfg = cfg.validate(spec.n_agents, spec.discrete)
        # the TD target's reward scale (None: unscaled; PLCQLConfig fills in the task's)
        self.reward_scale = 1.0 if cfg.reward_scale is None else float(cfg.reward_scale)
        self.spec = spec
        self.device = torch.device(device)
        if self.device.type == "cpu":
            SPEED.retain_freed_memory()  # no page faults for each update's activations
        if nets is None:
            torch.manual_seed(seed)  # parameter initialisation
            nets = PLCQLNetworks(spec, cfg)
        self.nets = nets.to(self.device)
        if optimizers is None:
            optimizers = make_optimizers(self.nets, cfg)
        self.critic_opt, self.actor_opt, self.par_opt = optimizers
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(seed)
        self.grad_hook = grad_hook
        # reference=True: the plain vectorised implementation (full concatenated critic
        # input for every counterfactual row, one unchunked pass). Same math and RNG
        # draws; used by tests as an oracle and by the benchmark as the baseline.
        self.reference = reference
        self._penalty_fns: dict[tuple[str, bool], Callable[..., torch.Tensor]] = {}
        self._compile_s = 0.0  # seconds the first compiled penalty call took
        # resolved speed settings (``prepare``); explicit settings resolve without measuring
        self.speed: SPEED.SpeedChoice | None = None
        self.num_updates = 0
        n = spec.n_agents
        w = torch.full((n,), 1.0 / n) if cfg.cf_weights is None else torch.tensor(cfg.cf_weights)
        self.cf_weights = w.to(self.device, torch.float32)
        if not spec.discrete:
            self.low, self.high, self.act_mask = (x.to(self.device) for x in spec.bounds())

    # ---- the update -------------------------------------------------------------------
    def update(self, b: Batch) -> UpdateResult:
        if self.speed is None:
            self.prepare(b.size)
        if not self.cfg.spec.critic:
            return self._bc_update(b)
        cfg, spec, nets = self.cfg, self.spec, self.nets
        n, B = spec.n_agents, b.size
        a_enc = _encode(b.actions, spec)  # (B, n, A)
        nan = torch.full((), float("nan"), device=self.device)
        # a round is policy_delay critic updates; its last one also steps the actors and
        # then moves every target once (CFCQL's ca_ratio schedule)
        actor_round = (self.num_updates + 1) % cfg.policy_delay == 0

        # (1) PAR target ------------------------------------------------------------
        tgt = self.par_target(b)
        k, logp_old, mask, a_next, y = tgt.k, tgt.logp_old, tgt.mask, tgt.a_next, tgt.y

        # (2) critic step: TD + counterfactual penalty -------------------------------
        self.critic_opt.zero_grad(set_to_none=True)
        stats, hs, hs_leaf = self._shared_state_block(b, a_enc)
        q = nets.critic(b.state, a_enc, stats=stats, hs=hs_leaf)  # (E, B)
        td = L.critic_td_loss(q, y)
        # the dataset-action half of xi_c, over the whole batch
        q_data_term = cfg.penalty_weight * self.cf_weights.sum() * q.mean(dim=1).sum()
        (td - q_data_term).backward()
        # sum_j mean_b of the cf term (detached)
        cf_value = self._penalty_backward(b, a_enc, hs=hs_leaf)
        if hs is not None:  # the TD step's and the penalty's gradients of the state block
            hs.backward(hs_leaf.grad)
        penalty = cfg.penalty_weight * cf_value - q_data_term.detach()
        critic_norm = self._step(self.critic_opt, list(nets.critic.parameters()), "critic")
        if cfg.target_update == "every-step":
            _polyak(nets.critic_target, nets.critic, cfg.tau)

        # (3) bandit reward with the updated critic ------------------------------------
        with torch.no_grad():
            q_next_online = nets.critic(b.next_state, a_next)  # (E, B)
            u = q_next_online.std(dim=0, unbiased=False) if cfg.ensemble > 1 else \
                torch.zeros(B, device=self.device)
            w = L.uncertainty_weight(u, cfg.temperature)
            r_par = L.bandit_reward(q_next_online[0], u, cfg.temperature,
                                    weighted=cfg.spec.uncertainty_weight,
                                    form=cfg.bandit_reward)

        # (4) delayed actor step; then all targets move once -------------------------------
        actor_loss, actor_norm, saturation = nan, nan, nan
        if actor_round:
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss, saturation = self._actor_loss(b, a_enc)
            actor_loss.backward()
            actor_norm = self._step(self.actor_opt, list(nets.actor.parameters()), "actor")
            _polyak(nets.actor_target, nets.actor, cfg.tau)
            if cfg.target_update == "with-actor":
                _polyak(nets.critic_target, nets.critic, cfg.tau)

        # (5) PAR policy: PPO on the contextual bandit ------------------------------------
        pg_loss = v_loss = clip_frac = nan
        if cfg.uses_par_policy:
            pg_loss, v_loss, clip_frac = par_ppo_update(
                nets.par, self.par_opt, b.next_state, k, logp_old, r_par, b.has_next, cfg,
                step=lambda: self._step(self.par_opt, list(nets.par.parameters()), "par"),
            )

        # (6) metrics, left on the device ---------------------------------------------------
        with torch.no_grad():
            if cfg.uses_par_policy:
                probs = torch.softmax(nets.par.logits(b.next_state), -1)  # (B, n)
                ks = torch.arange(1, n + 1, device=self.device, dtype=torch.float32)
                expected_k = (probs * ks).sum(-1).mean()
                par_ent = L.categorical_entropy(torch.log(probs.clamp_min(1e-12))).mean()
            else:
                expected_k = mask.sum(-1).float().mean()
                par_ent = nan
            k_used = mask.sum(-1).float()  # (B,) agents actually replaced
            ks_all = torch.arange(1, n + 1, device=self.device)
            hist = (k_used[:, None] == ks_all).float().mean(0)  # deterministic on any device
            u_mean = u.mean()
            if tgt.spacql_w is not None:
                # SPaCQL uses every k at once: its "distribution over k" is the weights w_k;
                # its uncertainty is per k (spacql/u_k*), not that of the k = n subset alone
                hist = tgt.spacql_w.mean(0)
                k_used = (tgt.spacql_w * ks_all).sum(-1)
                expected_k, u_mean = k_used.mean(), nan
            qd = q.detach()
            res = UpdateResult(
                update=self.num_updates,
                critic=CriticPhase(td=td.detach(), penalty=penalty, q_mean=qd.mean(),
                                   q_min=qd.min(), q_max=qd.max(), target_mean=y.mean(),
                                   grad_norm=critic_norm),
                actor=ActorPhase(updated=actor_round, loss=actor_loss.detach(),
                                 grad_norm=actor_norm, saturation=saturation),
                par=ParPhase(policy_loss=pg_loss.detach(), value_loss=v_loss.detach(),
                             entropy=par_ent, clip_frac=clip_frac.detach(),
                             expected_k=expected_k, u_q=u_mean, r_par=r_par.mean(),
                             w=w.mean(), used=cfg.uses_par_policy),
                target=TargetPhase(
                    mean_k=k_used.mean(), k_hist=hist, evals_per_transition=tgt.target_evals,
                    u_per_k=None if tgt.spacql_u is None else tgt.spacql_u.mean(1)),
            )
        self.num_updates += 1
        return res

    def _bc_update(self, b: Batch) -> UpdateResult:
        """Variant ``bc``: every update one actor step on behaviour cloning of each agent's
        logged actions (squared error on the tanh scale; discrete: their NLL). No critic,
        no targets, no PAR policy: their metrics are NaN."""
        nets, n = self.nets, self.spec.n_agents
        nan = torch.full((), float("nan"), device=self.device)
        self.actor_opt.zero_grad(set_to_none=True)
        if self.spec.discrete:
            logp = torch.log_softmax(nets.actor(b.obs, b.legal), -1)  # (B, n, K)
            loss, saturation = L.bc_loss_discrete(logp, b.actions), nan
        else:
            act, pre = nets.actor(b.obs)  # (B, n, A)
            data = L.unit_actions(b.actions, self.low, self.high, self.act_mask)
            loss = L.bc_loss_continuous(torch.tanh(pre), data, self.act_mask)
            saturation = L.action_saturation(pre, self.act_mask)
        loss.backward()
        norm = self._step(self.actor_opt, list(nets.actor.parameters()), "actor")
        res = UpdateResult(
            update=self.num_updates,
            critic=CriticPhase(td=nan, penalty=nan, q_mean=nan, q_min=nan, q_max=nan,
                               target_mean=nan, grad_norm=nan, used=False),
            actor=ActorPhase(updated=True, loss=loss.detach(), grad_norm=norm,
                             saturation=saturation),
            par=ParPhase(policy_loss=nan, value_loss=nan, entropy=nan, clip_frac=nan,
                         expected_k=nan, u_q=nan, r_par=nan, w=nan, used=False),
            target=TargetPhase(mean_k=nan, k_hist=torch.zeros(n, device=self.device),
                               evals_per_transition=0))
        self.num_updates += 1
        return res

    # ---- pieces ---------------------------------------------------------------------------
    def _shared_state_block(self, b: Batch, a_enc: torch.Tensor):
        """The critic's state block for the batch's states, computed once for the TD step
        and every penalty row (the rows of a transition share its state): (the batch's
        statistics where ``input_norm: batch`` else None, hs, a leaf copy of hs that the
        TD loss and the penalty chunks read and accumulate their gradients in); hs and
        the leaf are None on the plain reference path, which recomputes the block.

        With ``input_norm: batch`` the state columns are normalised with the batch's
        statistics: the penalty's rows repeat each transition's state the same number of
        times (n M' exact, m sampled), so their state statistics are the batch's."""
        critic = self.nets.critic
        stats = critic.stats_joint(b.state, a_enc) if critic.uses_batch_stats else None
        if self.reference:
            return stats, None, None
        hs = critic.state_block(b.state, stats=stats)  # (E, B, H)
        return stats, hs, hs.detach().requires_grad_(True)

    @torch.no_grad()
    def par_target(self, b: Batch) -> ParTarget:
        """[PLCQL Alg. 1 l.6-10] k ~ pi_par(.|s'), a k-subset, a'(k) and Y (or SPaCQL's Y)."""
        cfg, spec, nets, g = self.cfg, self.spec, self.nets, self.gen
        n, B = spec.n_agents, b.size
        reward = b.reward * self.reward_scale
        logp_old = None
        if cfg.uses_par_policy:
            par_logits = nets.par.logits(b.next_state)  # (B, n)
            k = P.sample_categorical(par_logits, g) + 1  # (B,) in 1..n
            logp_old = torch.log_softmax(par_logits, -1).gather(1, (k - 1)[:, None])[:, 0]
        else:
            kk = cfg.k if cfg.spec.target == "fixed" else n  # "full": every agent
            k = torch.full((B,), kk, device=self.device, dtype=torch.int64)
        k = torch.where(b.has_next, k, torch.full_like(k, n))  # no logged a' -> k = n
        pi_next = self._target_actions(b)  # (B, n, A) encoded
        logged_next = _encode(b.next_actions, spec)
        if cfg.spec.target == "every-k":
            masks = P.force_full_replacement(P.spacql_masks(B, n, g, self.device), b.has_next)
            a_next_all = P.replace_actions(logged_next, pi_next, masks)  # (n, B, n, A)
            if self.reference:  # the plain form: every subset's full critic input
                s_rep = b.next_state.repeat(n, 1)
                q_t = nets.critic_target(s_rep, a_next_all.reshape(n * B, n, -1))
                q_t = q_t.reshape(-1, n, B)
            else:  # one state block per next state for all n subsets
                q_t = nets.critic_target.forward_actions(b.next_state, a_next_all)
            q_t = q_t.transpose(0, 1)  # (n, E, B)
            y, w_k = L.spacql_target(reward, b.terminated, q_t, cfg.gamma)
            u_k = q_t.std(dim=1, unbiased=False)  # (n, B)
            # the bandit-reward/log path uses the k = n configuration
            return ParTarget(k, logp_old, masks[-1], a_next_all[-1], y, n, w_k, u_k)
        mask = P.force_full_replacement(P.subset_mask(k, n, g), b.has_next)
        a_next = P.replace_actions(logged_next, pi_next, mask)  # (B, n, A)
        q_t = nets.critic_target(b.next_state, a_next)  # (E, B)
        y = L.td_target(reward, b.terminated, q_t, cfg.gamma)
        return ParTarget(k, logp_old, mask, a_next, y, 1)

    def _step(self, opt: torch.optim.Optimizer, params: list[nn.Parameter],
              group: str) -> torch.Tensor:
        """All-reduce (data-parallel learners), clip, step. Clipping comes after the
        all-reduce, so every learner applies the same step. Returns the gradient norm
        before clipping (a device tensor; the largest agent's for the actors)."""
        if self.grad_hook is not None:
            self.grad_hook(params)
        max_norm = self.cfg.max_grad_norm
        if group == "critic":
            # CFCQL clips its twin critic's norm at max_grad_norm; the E-member ensemble
            # gets the same budget per pair of members (sqrt(E/2) x max_grad_norm)
            limit = float("inf") if max_norm is None else max_norm * (self.cfg.ensemble / 2) ** 0.5
            norm = nn.utils.clip_grad_norm_(params, limit, foreach=True)
        elif group == "actor":
            norm = clip_grad_norm_per_group(params, max_norm)  # each agent's actor (CFCQL)
        else:  # the PAR policy and its value baseline: PPO's step, unclipped
            norm = torch.zeros((), device=self.device)
        opt.step()
        return norm.detach()

    @torch.no_grad()
    def _target_actions(self, b: Batch) -> torch.Tensor:
        """Target actors' next actions, encoded for the critic: (B, n, A)."""
        spec, nets, cfg = self.spec, self.nets, self.cfg
        if spec.discrete:
            logits = nets.actor_target(b.next_obs, b.next_legal)
            return _encode(P.sample_categorical(logits, self.gen), spec)
        act, _ = nets.actor_target(b.next_obs)
        return P.smoothed_target_actions(act, self.low, self.high, self.act_mask,
                                         cfg.target_noise, cfg.target_noise_clip, self.gen)

    # ---- speed settings ------------------------------------------------------------------
    @property
    def penalty_precision(self) -> str:
        """The precision the penalty runs in ("auto" resolved by ``prepare``)."""
        p = self.speed.penalty_precision if self.speed is not None else self.cfg.penalty_precision
        return "float32" if p == "auto" else p

    @property
    def compiled(self) -> bool:
        c = self.speed.compile if self.speed is not None else self.cfg.compile
        return c is True and not self.reference

    def prepare(self, batch_size: int, hardware: SPEED.Hardware | None = None) -> SPEED.SpeedChoice:
        """Resolve ``penalty_precision``/``compile`` ("auto": probe the hardware, then time a
        few penalty chunks of this batch size in each candidate setting, about a second or
        two, plus compilation where compiled is tried). Compiles here, not in the first
        update, so update rates exclude compilation. Never touches the training RNG."""
        hw = hardware or SPEED.probe_hardware(self.device)
        if not self.cfg.spec.penalty:  # nothing to tune: the penalty is what is measured
            self.speed = SPEED.choose("float32", False, hw, None)
            return self.speed

        def measure(precision: str, compiled: bool) -> float:
            return self.measure_penalty(batch_size, precision, compiled)

        self.speed = SPEED.choose(self.cfg.penalty_precision, self.cfg.compile, hw, measure,
                                  compile_seconds=lambda: self._compile_s)
        self.prepare_compiled(batch_size)
        return self.speed

    def prepare_compiled(self, batch_size: int) -> None:
        """Compile the penalty now (not in the first update) where it is to run compiled."""
        if self.compiled and (self.penalty_precision, True) not in self._penalty_fns:
            self.measure_penalty(batch_size, self.penalty_precision, True, reps=1)
        if self._compile_s and self.speed is not None:
            self.speed = dataclasses.replace(self.speed, measured={
                **self.speed.measured, "compile_s": self._compile_s})

    def set_speed(self, choice: SPEED.SpeedChoice | dict[str, Any]) -> None:
        """Adopt settings resolved elsewhere (a checkpoint, or rank 0 of several learners),
        so a resumed run or every data-parallel learner computes with the same numerics."""
        self.speed = choice if isinstance(choice, SPEED.SpeedChoice) else \
            SPEED.SpeedChoice.from_dict(choice)

    def measure_penalty(self, batch_size: int, precision: str, compiled: bool,
                        reps: int = 5) -> float:
        """Microseconds of penalty forward + backward per transition: the median of ``reps``
        chunks after two warm-ups (the first compiles, where ``compiled``). The chunks are
        sliced from a random batch of ``batch_size`` exactly as an update slices its batch,
        so the compiled kernels are the ones training reuses. Random inputs come from a
        private generator (the training RNG is untouched); the gradients are cleared."""
        g = torch.Generator(device=self.device)
        g.manual_seed(12345)
        b = random_batch(self.spec, batch_size, self.device, torch.Generator().manual_seed(1))
        a_enc = _encode(b.actions, self.spec)
        fn = self._penalty_fn(precision, compiled)
        _, _, hs = self._shared_state_block(b, a_enc)  # as the update passes it
        inputs = self._penalty_inputs(b, a_enc, g, precision, hs)
        stats = self._penalty_stats(inputs)  # as the update passes them (one compilation)
        chunks = [(args, rows if stats is None else {**rows, "stats": stats})
                  for args, rows, _ in self._chunks(inputs)]
        per_chunk = batch_size / len(chunks)  # transitions a chunk stands for
        times = []
        for i in range(reps + 2):
            args, rows = chunks[i % len(chunks)]
            _sync(self.device)
            t0 = time.perf_counter()
            fn(*args, **rows).backward()
            _sync(self.device)
            dt = time.perf_counter() - t0
            if i == 0 and compiled and not self._compile_s:
                self._compile_s = dt
            if i >= 2:
                times.append(dt / per_chunk)
        self.nets.critic.zero_grad(set_to_none=True)
        return 1e6 * statistics.median(times)

    def _penalty_chunk(self, B: int, precision: str | None = None) -> int:
        precision = precision or self.penalty_precision
        if self.reference:
            return B  # the plain implementation: one unchunked pass
        if self.cfg.penalty_chunk:
            return self.cfg.penalty_chunk
        if self.device.type != "cpu":
            return B  # one large kernel per layer is best on accelerators
        # keep one chunk's hidden activations (E x rows x H) around 4 MiB (measured best on
        # a 2-core EPYC); a power of two, so common batch sizes split into equal chunks
        # (one compiled shape)
        per_transition = self.cfg.ensemble * self.spec.n_agents * max(self.cfg.critic_hidden)
        per_transition *= self._samples_per_agent()
        budget = (1 << 21) if precision == "bfloat16" else (1 << 20)
        chunk = max(16, budget // max(per_transition, 1))
        return min(B, 1 << (chunk.bit_length() - 1))

    def _samples_per_agent(self) -> int:
        if self.spec.discrete:
            return self.spec.n_actions_max
        mult = 3 if self.cfg.cql_sampling == "uniform+policy" else 1
        return self.cfg.cql_samples * (1 if self.cfg.penalty_form == "expectation" else mult)

    def _cf_candidates(self, b: Batch, gen: torch.Generator | None = None,
                       idx: torch.Tensor | None = None
                       ) -> tuple[torch.Tensor, torch.Tensor | float]:
        """Continuous penalty samples (n, X, M', A), agent-major, and log densities (n, X, M').

        X = B: every agent at every transition (the exact term). ``idx`` (n, R): agent i's
        candidates only at transitions ``idx[i]`` (the sampled term's rows), so X = R and
        no random numbers are drawn for counterfactuals the estimator does not use."""
        cfg, g = self.cfg, (gen or self.gen)
        n, A = self.spec.n_agents, self.spec.act_dim
        X = b.size if idx is None else idx.shape[1]
        M = cfg.cql_samples
        low, high, mask = self.low, self.high, self.act_mask
        lo, hi, m = low[:, None, None], high[:, None, None], mask[:, None, None]  # (n,1,1,A)
        agents = torch.arange(n, device=self.device)[:, None]

        def policy(o: torch.Tensor) -> torch.Tensor:  # (n, X, 1, A)
            pi = self.nets.actor(o)[0].transpose(0, 1)  # (n, B, A)
            return (pi if idx is None else pi[agents, idx])[:, :, None]

        with torch.no_grad():
            if cfg.penalty_form == "expectation":
                noise = torch.randn((n, X, M, A), generator=g, device=self.device)
                cand = policy(b.obs) + cfg.cql_policy_noise * noise * m
                return torch.maximum(torch.minimum(cand, hi), lo) * m, 0.0
            u = torch.rand((n, X, M, A), generator=g, device=self.device)
            uni = (lo + u * (hi - lo)) * m
            width = torch.where(mask > 0, high - low, torch.ones_like(high))
            log_uni = (-torch.log(width).sum(-1)).view(n, 1, 1).expand(n, X, M)
            if cfg.cql_sampling == "uniform":
                return uni, log_uni
            parts, logds = [uni], [log_uni]
            sig = cfg.cql_policy_noise
            d = mask.sum(-1).view(n, 1, 1)
            for o in (b.obs, b.next_obs):
                pi = policy(o)
                eps = torch.randn((n, X, M, A), generator=g, device=self.device) * sig * m
                parts.append(torch.maximum(torch.minimum(pi + eps, hi), lo) * m)
                logds.append(-0.5 * (eps / sig).pow(2).sum(-1)
                             - d * (np.log(sig) + 0.5 * np.log(2 * np.pi)))
            return torch.cat(parts, dim=2), torch.cat(logds, dim=2)

    def _penalty_term(self, s: torch.Tensor, a: torch.Tensor, cand: torch.Tensor | None,
                      logd: torch.Tensor | float, legal: torch.Tensor | None,
                      w_rows: torch.Tensor | None = None,
                      precision: str = "float32", stats=None,
                      fused: bool = False, hs: torch.Tensor | None = None) -> torch.Tensor:
        """sum over members and rows of the chunk's counterfactual term (a scalar).

        Exact: s (b, S), a (b, n, A), cand (n, b, X, A). Sampled (``w_rows`` (n, r) given,
        the rows' weights lambda_i n / m, 0 on padding): s (n, r, S) and a (n, r, n, A)
        are agent i's rows (``AgentRows``), cand, logd and legal hold those rows.
        ``stats``: the whole call's batch normalisation (``input_norm: batch``), so that
        chunks see the statistics of every row, not their own. ``fused``: the critic's
        formulation for ``torch.compile`` (``QEnsemble.agent_contrib``/``head``). ``hs``:
        the rows' critic state block (``_shared_state_block``), s then None."""
        cfg, critic = self.cfg, self.nets.critic
        weights = self.cf_weights if w_rows is None else w_rows
        with torch.autocast(self.device.type, dtype=torch.bfloat16,
                            enabled=precision == "bfloat16"):
            if w_rows is not None:
                q = critic.counterfactual_rows(s, a, cand, stats=stats,
                                               fused=fused, hs=hs)  # (E, n, r, X)
            elif self.spec.discrete:
                q = critic.counterfactual_onehot(s, a, stats=stats, hs=hs)  # (E, n, b, K)
            elif self.reference:
                q = critic.naive_counterfactual(s, a, cand, stats)  # (E, n, b, M')
            else:
                q = critic.counterfactual(s, a, cand, stats=stats, fused=fused, hs=hs)
        q = q.float()
        if self.spec.discrete:
            term = L.cf_logsumexp_discrete(q, legal, weights, cfg.lse_temperature)
        elif cfg.penalty_form == "expectation":
            term = L.cf_expectation(q, weights)
        else:
            term = L.cf_logsumexp(q, logd, weights, cfg.lse_temperature)
        return term.sum()

    def _penalty_fn(self, precision: str, compiled: bool) -> Callable[..., torch.Tensor]:
        """The chunk penalty in ``precision``, compiled or eager (cached per setting)."""
        compiled = compiled and not self.reference
        key = (precision, compiled)
        if key not in self._penalty_fns:
            def fn(s, a, cand, logd, legal, w_rows=None, stats=None, hs=None):
                return self._penalty_term(s, a, cand, logd, legal, w_rows, precision, stats,
                                          fused=compiled, hs=hs)

            self._penalty_fns[key] = torch.compile(fn, dynamic=False) if compiled else fn
        return self._penalty_fns[key]

    def _penalty_inputs(self, b: Batch, a_enc: torch.Tensor, gen: torch.Generator | None = None,
                        precision: str | None = None, hs: torch.Tensor | None = None
                        ) -> PenaltyInputs:
        """The penalty's inputs with a leading row axis the chunks slice (dim 0 of s and a
        for the exact term, dim 1 of everything else). Exact: s (B, S), a (B, n, A),
        candidates (n, B, M', A), log densities, legal masks (n, B, K). Sampled (m agents
        per transition): agent-grouped rows (``L.agent_rows``), s (n, R, S), a (n, R, n, A),
        the chosen agents' candidates (n, R, M', A) and row weights lambda_i n / m.
        ``hs``: the batch's critic state block (a leaf), which the chunks read in place of
        recomputing it from s (s then feeds only the batch statistics)."""
        cfg, B, n = self.cfg, b.size, self.spec.n_agents
        legal = b.legal.transpose(0, 1) if self.spec.discrete else None  # (n, B, K)
        m = cfg.sampled_agents("penalty_agents", n)
        if m is None:
            cand, logd = (None, 0.0) if self.spec.discrete else self._cf_candidates(b, gen)
            return PenaltyInputs(b.state, a_enc, cand, logd, legal, None,
                                 self._penalty_chunk(B, precision), hs)
        slots, chunk = self._row_layout(B, m, precision)
        rows = L.agent_rows(n, m, B, gen or self.gen, self.device, slots=slots)
        agents = torch.arange(n, device=self.device)[:, None]
        idx = rows.idx
        cand, logd = None, 0.0
        if not self.spec.discrete:
            # the chosen rows' candidates only, drawn for the rows before padding (so the
            # draws do not depend on the chunk layout); padding slots (weight 0) repeat
            # the first row's
            r0 = L.agent_slots(n, m, B)
            cand, logd = self._cf_candidates(b, gen, idx[:, :r0])
            if slots > r0:
                cand = torch.cat([cand, cand[:, :1].expand(-1, slots - r0, -1, -1)], 1)
                if not isinstance(logd, float):
                    logd = torch.cat([logd, logd[:, :1].expand(-1, slots - r0, -1)], 1)
        # the rows' states only where something reads them: the recomputed state block,
        # or the batch statistics (the shared block replaces them otherwise)
        s_rows = b.state[idx] if hs is None or self.nets.critic.uses_batch_stats else None
        return PenaltyInputs(
            s_rows, a_enc[idx], cand, logd,
            None if legal is None else legal[agents, idx],
            self.cf_weights[:, None] * rows.weight, chunk, hs, idx)

    def _row_layout(self, B: int, m: int, precision: str | None = None) -> tuple[int, int]:
        """Slots R per agent and the chunk (in slots) for the sampled penalty: R the least
        multiple of equal chunks >= m ceil(B / n), so every chunk has one shape (one
        compilation) and the chunks stay cache-sized as the exact path's do."""
        R = L.agent_slots(self.spec.n_agents, m, B)
        target = self._penalty_chunk(B, precision)  # >= R (one chunk) off the CPU path
        n_chunks = -(-R // target)
        chunk = -(-R // n_chunks)
        return chunk * n_chunks, chunk

    def _chunks(self, p: PenaltyInputs) -> Iterator[tuple]:
        """The penalty's arguments chunk by chunk (exact: transitions; sampled: slots)."""
        total = p.a.shape[0] if p.w_rows is None else p.a.shape[1]
        for s0 in range(0, total, p.chunk):
            sl = slice(s0, min(total, s0 + p.chunk))
            if p.w_rows is None:
                s, a, w = p.s[sl], p.a[sl], {}
            else:
                s = None if p.s is None else p.s[:, sl]
                a, w = p.a[:, sl], {"w_rows": p.w_rows[:, sl]}
            if p.hs is not None:
                # each chunk reads its slice or gather of the shared state block as a leaf
                # of its own, whose gradient ``_add_chunk_grad`` adds into the batch's: a
                # view of the batch's leaf would make every chunk's backward allocate,
                # zero-fill and add a batch-sized gradient (at paper shapes 32 chunks, a
                # tenth of the eager update)
                view = p.hs[:, sl] if p.idx is None else p.hs[:, p.idx[:, sl]]
                w["hs"] = view.detach().requires_grad_(True)
                s = None
            yield (s, a, None if p.cand is None else p.cand[:, sl],
                   p.logd if isinstance(p.logd, float) else p.logd[:, sl],
                   None if p.legal is None else p.legal[:, sl]), w, sl

    @staticmethod
    def _add_chunk_grad(p: PenaltyInputs, sl: slice, leaf: torch.Tensor | None) -> None:
        """Adds a chunk's state-block gradient (its leaf's, ``_chunks``) into the batch's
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
            g.index_add_(1, p.idx[:, sl].reshape(-1),
                         leaf.grad.reshape(g.shape[0], -1, g.shape[-1]))

    def _penalty_stats(self, p: PenaltyInputs):
        """``input_norm: batch``: the statistics of all the penalty's rows (one call in
        CFCQL), computed before chunking; None otherwise."""
        critic = self.nets.critic
        if not critic.uses_batch_stats:
            return None
        with torch.no_grad():
            if p.w_rows is None:
                return critic.stats_counterfactual(p.s, p.a, p.cand)
            return critic.stats_rows(p.s, p.a, p.cand, valid=p.w_rows > 0)

    def _penalty_backward(self, b: Batch, a_enc: torch.Tensor,
                          gen: torch.Generator | None = None,
                          hs: torch.Tensor | None = None) -> torch.Tensor:
        """Backward of alpha * sum_j mean_b cf_term, in cache-sized chunks of the batch.

        The chunks' gradients add up to the full batch's exactly; returns the detached
        value sum_j mean_b cf_term (alpha not applied). ``hs``: the shared state block's
        leaf (``_shared_state_block``), which receives the state block's gradient.
        """
        cfg, B = self.cfg, b.size
        if cfg.penalty_weight == 0:
            return torch.zeros((), device=self.device)
        inputs = self._penalty_inputs(b, a_enc, gen, hs=hs)
        fn = self._penalty_fn(self.penalty_precision, self.compiled)
        stats = self._penalty_stats(inputs)
        total = torch.zeros((), device=self.device)
        for args, rows, sl in self._chunks(inputs):
            if stats is not None:
                rows = {**rows, "stats": stats}
            part = fn(*args, **rows) / B
            (cfg.penalty_weight * part).backward()
            self._add_chunk_grad(inputs, sl, rows.get("hs"))
            total = total + part.detach()
        return total

    def _actor_loss(self, b: Batch, a_enc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each agent maximises Q_1(s, a_i = pi_i(o_i), a_-i from the dataset). -> (loss,
        the fraction of the actors' action components at a bound on this batch; NaN on
        discrete tasks)."""
        nets, cfg = self.nets, self.cfg
        first = slice(0, 1)
        m = cfg.sampled_agents("actor_agents", self.spec.n_agents)
        if m is not None:
            return self._actor_loss_sampled(b, a_enc, m)
        if self.spec.discrete:
            logits = nets.actor(b.obs, b.legal)
            with torch.no_grad():
                q1 = nets.critic.counterfactual_onehot(b.state, a_enc, first)[0]  # (n, B, K)
            loss, _ = L.actor_loss_discrete(logits, q1.transpose(0, 1), cfg.actor_entropy,
                                            bc=cfg.bc_weight, data_actions=b.actions)
            return loss, torch.full((), float("nan"), device=self.device)
        act, pre = nets.actor(b.obs)  # (B, n, A)
        cand = act.transpose(0, 1).unsqueeze(2)  # (n, B, 1, A)
        q1 = nets.critic.counterfactual(b.state, a_enc, cand, first, detach=True)  # (1,n,B,1)
        return (L.actor_loss_continuous(q1[0, :, :, 0], pre, self.act_mask, cfg.actor_reg,
                                        cfg.actor_reg_on, bc=cfg.bc_weight,
                                        data_unit=self._data_unit(b)),
                L.action_saturation(pre, self.act_mask))

    def _data_unit(self, b: Batch) -> torch.Tensor | None:
        """The data's actions on the actors' tanh scale, for the behaviour-regularised
        actor (``actor_bc`` > 0); None otherwise."""
        if self.cfg.bc_weight <= 0:
            return None
        return L.unit_actions(b.actions, self.low, self.high, self.act_mask)

    def _actor_loss_sampled(self, b: Batch, a_enc: torch.Tensor, m: int
                            ) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor loss over m agents drawn per transition: unbiased for the mean over
        agents, with m critic rows per transition instead of n. The rows are grouped by
        agent as the sampled penalty's are (``L.agent_rows``): every actor gets about
        m B / n rows at every actor update (none missed while B >= n)."""
        nets, cfg, n, B = self.nets, self.cfg, self.spec.n_agents, b.size
        first = slice(0, 1)
        rows = L.agent_rows(n, m, B, self.gen, self.device)
        idx, agents = rows.idx, torch.arange(n, device=self.device)[:, None]
        s_rows, a_rows = b.state[idx], a_enc[idx]  # (n, R, S), (n, R, n, A)
        if self.spec.discrete:
            logits = nets.actor(b.obs, b.legal)[idx, agents]  # (n, R, K)
            with torch.no_grad():
                stats = nets.critic.stats_rows(s_rows, a_rows, None, valid=rows.weight > 0) \
                    if nets.critic.uses_batch_stats else None
                q1 = nets.critic.counterfactual_rows(s_rows, a_rows, None, first,
                                                     stats=stats)[0]
            loss, _ = L.actor_loss_discrete(logits, q1, cfg.actor_entropy, rows.weight,
                                            bc=cfg.bc_weight,
                                            data_actions=b.actions[idx, agents])
            return loss, torch.full((), float("nan"), device=self.device)
        act, pre = nets.actor(b.obs)  # (B, n, A)
        cand = act[idx, agents].unsqueeze(2)  # (n, R, 1, A)
        stats = nets.critic.stats_rows(s_rows, a_rows, cand, valid=rows.weight > 0) \
            if nets.critic.uses_batch_stats else None  # padding slots excluded
        q1 = nets.critic.counterfactual_rows(s_rows, a_rows, cand, first, detach=True,
                                             stats=stats)
        return (L.actor_loss_continuous(q1[0, :, :, 0], pre, self.act_mask, cfg.actor_reg,
                                        cfg.actor_reg_on, rows.weight, bc=cfg.bc_weight,
                                        data_unit=self._data_unit(b)),
                L.action_saturation(pre, self.act_mask))  # every agent's, on the batch

    # ---- checkpointing -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Networks, targets, optimisers, RNG stream and counters (a copy, never aliased)."""
        return copy.deepcopy({
            "nets": self.nets.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "par_opt": self.par_opt.state_dict(),
            "rng": self.gen.get_state(),
            "num_updates": self.num_updates,
            "config": self.cfg.to_dict(),
            "speed": self.speed.to_dict() if self.speed is not None else None,
        })

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.nets.load_state_dict(state["nets"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.par_opt.load_state_dict(state["par_opt"])
        self.gen.set_state(state["rng"].cpu() if hasattr(state["rng"], "cpu") else state["rng"])
        self.num_updates = int(state["num_updates"])
        if state.get("speed") and "auto" in (self.cfg.penalty_precision, self.cfg.compile):
            self.restore_speed(state["speed"])

    def restore_speed(self, stored: dict[str, Any]) -> None:
        """On resume: keep what "auto" chose before (same numerics as the interrupted run);
        settings the config gives explicitly win over the stored ones."""
        choice = SPEED.SpeedChoice.from_dict(stored)
        if self.cfg.penalty_precision != "auto":
            choice = dataclasses.replace(choice, penalty_precision=self.cfg.penalty_precision)
        if self.cfg.compile != "auto":
            choice = dataclasses.replace(choice, compile=bool(self.cfg.compile))
        self.set_speed(choice)

    def parameters(self) -> Iterable[nn.Parameter]:
        return self.nets.parameters()
