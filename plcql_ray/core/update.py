"""One PLCQL update on a batch of tensors (Jin & Montana, Algorithm 1; docs/algorithm.md).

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
from collections.abc import Callable, Iterable, Mapping
from typing import Any, NamedTuple

import torch
from torch import nn

from plcql_ray.core import losses as L
from plcql_ray.core import par as P
from plcql_ray.core import speed as SPEED
from plcql_ray.core.batch import Batch, encode_actions
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import PLCQLNetworks
from plcql_ray.core.penalty import CounterfactualPenalty
from plcql_ray.core.results import (
    ActorPhase,
    CriticPhase,
    ParPhase,
    TargetPhase,
    UpdateResult,
)
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.steps import ActorObjective, clip_grad_norm_per_group, par_ppo_update

GradHook = Callable[[list[nn.Parameter]], None]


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
    order: torch.Tensor | None = None  # (B, n) par_agents scored: the subset's draw order


def optimizer_groups(nets: PLCQLNetworks, cfg: CoreConfig) -> list[tuple[str, nn.Module, float]]:
    """(name, module, learning rate) of each network group with an optimiser of its own:
    critic ensemble, actors, PAR policy + value, and the coverage model's predictor where
    the reward uses one. The RLlib learner registers its optimisers under these names."""
    groups = [("critic", nets.critic, cfg.critic_lr), ("actor", nets.actor, cfg.actor_lr),
              ("par", nets.par, cfg.par_lr)]
    if nets.coverage is not None:
        groups.append(("coverage", nets.coverage.predictor, cfg.critic_lr))
    return groups


def make_optimizers(nets: PLCQLNetworks, cfg: CoreConfig) -> tuple[torch.optim.Optimizer, ...]:
    """One ``adam`` per ``optimizer_groups`` entry, in that order."""
    return tuple(adam(m.parameters(), lr) for _, m, lr in optimizer_groups(nets, cfg))


def adam(params: Iterable[nn.Parameter], lr: float) -> torch.optim.Optimizer:
    """Adam with torch's fused kernel (one kernel per parameter for the whole step; on CPU
    about 3x faster than the multi-tensor ``foreach`` form on these networks, which
    matters most for the PAR policy's four PPO steps per update), where the parameters'
    device has one; ``foreach`` elsewhere."""
    params = list(params)
    fused = all(p.device.type in ("cpu", "cuda") for p in params)
    return torch.optim.Adam(params, lr=lr, fused=fused, foreach=None if fused else True)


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
        # one per ``optimizer_groups`` entry, in its order
        self.critic_opt, self.actor_opt, self.par_opt = optimizers[:3]
        self.coverage_opt = optimizers[3] if self.nets.coverage is not None else None
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(seed)
        self.grad_hook = grad_hook
        # reference=True: the plain vectorised implementation (full concatenated critic
        # input for every counterfactual row, one unchunked pass). Same math and RNG
        # draws; used by tests as an oracle and by the benchmark as the baseline.
        self.reference = reference
        # resolved speed settings (``prepare``); explicit settings resolve without measuring
        self.speed: SPEED.SpeedChoice | None = None
        self.num_updates = 0
        n = spec.n_agents
        w = torch.full((n,), 1.0 / n) if cfg.cf_weights is None else torch.tensor(cfg.cf_weights)
        self.cf_weights = w.to(self.device, torch.float32)
        if not spec.discrete:
            self.low, self.high, self.act_mask = (x.to(self.device) for x in spec.bounds())
        self.penalty = CounterfactualPenalty(cfg, spec, self.nets, self.device, self.gen,
                                             self.cf_weights, reference)
        self.actor_objective = ActorObjective(cfg, spec, self.nets, self.device, self.gen)

    # ---- the update -------------------------------------------------------------------
    def update(self, b: Batch) -> UpdateResult:
        if self.speed is None:
            self.prepare(b.size)
        if not self.cfg.spec.critic:
            return self._bc_update(b)
        cfg, spec, nets = self.cfg, self.spec, self.nets
        n, B = spec.n_agents, b.size
        a_enc = encode_actions(b.actions, spec)  # (B, n, A)
        nan = torch.full((), float("nan"), device=self.device)
        # a round is policy_delay critic updates; its last one also steps the actors and
        # then moves every target once (CFCQL's ca_ratio schedule)
        actor_round = (self.num_updates + 1) % cfg.policy_delay == 0

        # (1) PAR target ------------------------------------------------------------
        tgt = self.par_target(b)
        k, logp_old, mask, a_next, y = tgt.k, tgt.logp_old, tgt.mask, tgt.a_next, tgt.y

        # (2) critic step: TD + counterfactual penalty -------------------------------
        self.critic_opt.zero_grad(set_to_none=True)
        stats, hs, hs_leaf = self.shared_state_block(b, a_enc)
        q = nets.critic(b.state, a_enc, stats=stats, hs=hs_leaf)  # (E, B)
        rows = None
        if cfg.critic_bootstrap > 0:
            rows = torch.rand(q.shape, generator=self.gen, device=self.device) < \
                cfg.critic_bootstrap
        td = L.critic_td_loss(q, y, rows)
        # the dataset-action half of xi_c, over the whole batch
        q_data_term = cfg.penalty_weight * self.cf_weights.sum() * q.mean(dim=1).sum()
        (td - q_data_term).backward()
        # sum_j mean_b of the cf term (detached)
        cf_value = self.penalty_backward(b, a_enc, hs=hs_leaf)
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
        novelty = self.coverage_step(b, a_enc, a_next) if nets.coverage is not None else None
        with torch.no_grad():
            r_par = L.bandit_reward(q_next_online[0], u, cfg.temperature,
                                    weighted=cfg.spec.uncertainty_weight,
                                    form=cfg.bandit_reward,
                                    q_mean=q_next_online.mean(dim=0) if cfg.bandit_reward
                                    in ("lower-confidence", "coverage-priced") else None,
                                    beta=cfg.lcb_beta, novelty=novelty,
                                    price=cfg.coverage_price)

        # (4) delayed actor step; then all targets move once -------------------------------
        actor_loss, actor_norm, saturation = nan, nan, nan
        if actor_round:
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss, saturation = self.actor_loss(b, a_enc)
            actor_loss.backward()
            actor_norm = self._step(self.actor_opt, list(nets.actor.parameters()), "actor")
            _polyak(nets.actor_target, nets.actor, cfg.tau)
            if cfg.target_update == "with-actor":
                _polyak(nets.critic_target, nets.critic, cfg.tau)

        # (5) PAR policy: PPO on the contextual bandit ------------------------------------
        pg_loss = v_loss = clip_frac = nan
        par_trained = cfg.uses_par_policy and self.num_updates >= cfg.par_warmup_updates
        if par_trained:
            pg_loss, v_loss, clip_frac = par_ppo_update(
                nets.par, self.par_opt, b.next_state, k, logp_old, r_par, b.has_next, cfg,
                step=lambda: self._step(self.par_opt, list(nets.par.parameters()), "par"),
                order=tgt.order,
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
                             w=w.mean(), used=par_trained,
                             novelty=None if novelty is None else novelty.mean()),
                target=TargetPhase(
                    mean_k=k_used.mean(), k_hist=hist, evals_per_transition=tgt.target_evals,
                    u_per_k=None if tgt.spacql_u is None else tgt.spacql_u.mean(1)),
            )
        self.num_updates += 1
        return res

    def coverage_step(self, b: Batch, a_enc: torch.Tensor, a_next: torch.Tensor
                      ) -> torch.Tensor:
        """One step of the coverage model on the batch's (s, a), then the relative novelty
        (B,) of the targets' (s', a'(k)) under the updated model (``coverage-priced``)."""
        cov = self.nets.coverage
        self.coverage_opt.zero_grad(set_to_none=True)
        err_data = cov.error(b.state, a_enc)  # (B,)
        err_data.mean().backward()
        self._step(self.coverage_opt, list(cov.predictor.parameters()), "coverage")
        with torch.no_grad():
            return L.relative_novelty(cov.error(b.next_state, a_next), err_data.detach())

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
    def shared_state_block(self, b: Batch, a_enc: torch.Tensor):
        """The critic's state block, computed once for the TD step and every penalty row
        (``CounterfactualPenalty.state_block``): (batch statistics or None, hs, its leaf)."""
        return self.penalty.state_block(b, a_enc)

    def penalty_backward(self, b: Batch, a_enc: torch.Tensor,
                         gen: torch.Generator | None = None,
                         hs: torch.Tensor | None = None) -> torch.Tensor:
        """Backward of alpha * sum_j mean_b cf_term in chunks, at the resolved speed
        settings; returns sum_j mean_b cf_term (detached, alpha not applied)."""
        return self.penalty.backward(b, a_enc, self.penalty_precision, self.compiled,
                                     gen, hs)

    @torch.no_grad()
    def par_target(self, b: Batch) -> ParTarget:
        """[PLCQL Alg. 1 l.6-10] k ~ pi_par(.|s'), a k-subset, a'(k) and Y (or SPaCQL's Y)."""
        cfg, spec, nets, g = self.cfg, self.spec, self.nets, self.gen
        n, B = spec.n_agents, b.size
        reward = b.reward * self.reward_scale
        logp_old = scores = None
        if cfg.uses_par_policy:
            par_logits, scores = nets.par.logits_and_scores(b.next_state)  # (B, n) each
            k = P.sample_categorical(par_logits, g) + 1  # (B,) in 1..n
            logp_old = torch.log_softmax(par_logits, -1).gather(1, (k - 1)[:, None])[:, 0]
        else:
            kk = cfg.k if cfg.spec.target == "fixed" else n  # "full": every agent
            k = torch.full((B,), kk, device=self.device, dtype=torch.int64)
        k = torch.where(b.has_next, k, torch.full_like(k, n))  # no logged a' -> k = n
        order = None
        if scores is not None:  # par_agents scored: which k agents, from the scores
            subset, order = P.scored_subset(k, scores, g)
            logp_old = logp_old + P.plackett_luce_logp(scores, order, k)
        pi_next = self._target_actions(b)  # (B, n, A) encoded
        logged_next = encode_actions(b.next_actions, spec)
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
        if order is None:
            subset = P.subset_mask(k, n, g)
        mask = P.force_full_replacement(subset, b.has_next)
        a_next = P.replace_actions(logged_next, pi_next, mask)  # (B, n, A)
        q_t = nets.critic_target(b.next_state, a_next)  # (E, B)
        y = L.td_target(reward, b.terminated, q_t, cfg.gamma)
        return ParTarget(k, logp_old, mask, a_next, y, 1, order=order)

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
        else:  # the PAR policy and its value baseline (PPO's step), the coverage model:
            # unclipped
            norm = torch.zeros((), device=self.device)
        opt.step()
        return norm.detach()

    @torch.no_grad()
    def _target_actions(self, b: Batch) -> torch.Tensor:
        """Target actors' next actions, encoded for the critic: (B, n, A)."""
        spec, nets, cfg = self.spec, self.nets, self.cfg
        if spec.discrete:
            logits = nets.actor_target(b.next_obs, b.next_legal)
            return encode_actions(P.sample_categorical(logits, self.gen), spec)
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
            return self.penalty.measure(batch_size, precision, compiled)

        self.speed = SPEED.choose(self.cfg.penalty_precision, self.cfg.compile, hw, measure,
                                  compile_seconds=lambda: self.penalty.compile_s)
        self.prepare_compiled(batch_size)
        return self.speed

    def prepare_compiled(self, batch_size: int) -> None:
        """Compile the penalty now (not in the first update) where it is to run compiled."""
        if self.compiled and not self.penalty.has(self.penalty_precision, True):
            self.penalty.measure(batch_size, self.penalty_precision, True, reps=1)
        if self.penalty.compile_s and self.speed is not None:
            self.speed = dataclasses.replace(self.speed, measured={
                **self.speed.measured, "compile_s": self.penalty.compile_s})

    def set_speed(self, choice: SPEED.SpeedChoice | dict[str, Any]) -> None:
        """Adopt settings resolved elsewhere (a checkpoint, or rank 0 of several learners),
        so a resumed run or every data-parallel learner computes with the same numerics."""
        self.speed = choice if isinstance(choice, SPEED.SpeedChoice) else \
            SPEED.SpeedChoice.from_dict(choice)

    def actor_loss(self, b: Batch, a_enc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The actors' loss on this batch and their saturation (``ActorObjective``)."""
        return self.actor_objective.loss(b, a_enc)

    # ---- checkpointing -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Networks, targets, optimisers, RNG stream and counters (a copy, never aliased)."""
        return copy.deepcopy({
            "nets": self.nets.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "par_opt": self.par_opt.state_dict(),
            **({} if self.coverage_opt is None else
               {"coverage_opt": self.coverage_opt.state_dict()}),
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
        if self.coverage_opt is not None:
            self.coverage_opt.load_state_dict(state["coverage_opt"])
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
