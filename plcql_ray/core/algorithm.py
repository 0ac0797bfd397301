"""One PLCQL update: Algorithm 1 of Jin & Montana, in order (docs/algorithm.md).

``update`` calls the steps: (1) the PAR target, which the method supplies
(``core.variants``); (2) the critic step, TD plus the counterfactual penalty; (3) the
uncertainty-weighted bandit reward with the updated critic; (4) every ``policy_delay``
critic updates, the actors' step and the targets' Polyak move; (5) PPO on the PAR
policy. Each optimiser touches only its own networks; targets are computed without
gradients; the actors' and the PAR policy's losses read the critic detached.

The costly functions (the critic's gradient, SPaCQL's target, the PPO epochs) come from
the updater's path: ``PlainPath`` here, which states them plainly on autograd, or the
speed package's ``FastPath``, the same math and random draws computed faster.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import nn

from plcql_ray.core import losses
from plcql_ray.core import par as par_math
from plcql_ray.core.batch import Batch, encode_actions
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import PARPolicy, PLCQLNetworks
from plcql_ray.core.penalty import Bounds, counterfactual_term
from plcql_ray.core.results import ActorPhase, CriticPhase, ParPhase, TargetPhase, UpdateResult
from plcql_ray.core.steps import ActorObjective
from plcql_ray.core.variants import CriticGrad, ParTarget, bootstrap_rows
from plcql_ray.core.variants import Learner as TargetLearner


class Learner(TargetLearner, Protocol):
    """What the update reads and advances of the learner (``core.update.PLCQLUpdater``)."""

    cfg: CoreConfig
    modules: Modules
    nets: PLCQLNetworks  # modules.nets
    cf_weights: torch.Tensor  # (n,) lambda_i
    box: Bounds | None  # continuous actions' bounds
    actor_objective: ActorObjective
    num_updates: int

    def apply_gradients(self, group: str) -> torch.Tensor: ...


@dataclass(frozen=True)
class Modules:
    """The learner's networks and their optimisers, one per ``optimizer_groups`` entry
    (``core.update``): each optimiser steps only its own networks."""

    nets: PLCQLNetworks  # critic ensemble and target, actors and targets, PAR policy, ...
    critic_opt: torch.optim.Optimizer
    actor_opt: torch.optim.Optimizer
    par_opt: torch.optim.Optimizer
    coverage_opt: torch.optim.Optimizer | None  # the coverage-priced reward's model
    method_opt: torch.optim.Optimizer | None = None  # a method's own networks (MAICQ)


@dataclass(frozen=True)
class CriticStep:
    loss: CriticGrad
    grad_norm: torch.Tensor  # before clipping


@dataclass(frozen=True)
class BanditReward:
    """Step 3: the PAR policy's reward for the k each transition drew."""

    u: torch.Tensor  # (B,) std_j Q_j(s', a'(k)), the online ensemble's disagreement
    w: torch.Tensor  # (B,) sigmoid(-u T) + 0.5
    r_par: torch.Tensor  # (B,)
    novelty: torch.Tensor | None  # (B,) coverage-priced only


@dataclass(frozen=True)
class ActorStep:
    loss: torch.Tensor
    grad_norm: torch.Tensor  # the largest agent's, before clipping
    saturation: torch.Tensor  # share of action components at a bound (NaN: discrete)


@dataclass(frozen=True)
class ParStep:
    policy_loss: torch.Tensor  # the last PPO epoch's clipped surrogate
    value_loss: torch.Tensor
    clip_frac: torch.Tensor
    trained: bool  # False before ``par_warmup`` and for methods without a PAR policy


def update(up: Learner, b: Batch) -> UpdateResult:
    """One update of Algorithm 1 on batch ``b``."""
    cfg = up.cfg
    if not cfg.method.critic:
        return behaviour_cloning_update(up, b)
    a = encode_actions(b.actions, up.spec)  # (B, n, A)
    # a round is policy_delay critic updates; its last one also steps the actors and then
    # moves every target once (CFCQL's ca_ratio schedule)
    actor_round = (up.num_updates + 1) % cfg.policy_delay == 0

    target = cfg.method.target(up, b)  # (1) k, the replaced subset, a'(k), Y  [l.6-10]
    critic = critic_step(up, b, a, target.y)  # (2) TD + xi_c  [l.11-14]
    if cfg.target_update == "every-step":
        polyak(up.nets.critic_target, up.nets.critic, cfg.tau)
    reward = bandit_reward(up, b, a, target)  # (3) w Q_1 at a'(k)  [l.15-18]
    actor = None
    if actor_round:
        actor = actor_step(up, b, a)  # (4) the actors  [l.20-23]
        move_targets(up)  # then every target once  [l.24-25]
    par = par_step(up, b, target, reward)  # (5) PPO on pi_par  [l.19, 26-27]

    result = summarise(up, b, target, critic, reward, actor, par)
    up.num_updates += 1
    return result


def critic_step(up: Learner, b: Batch, a: torch.Tensor, y: torch.Tensor) -> CriticStep:
    """Minimise sum_j mean_b (Q_j(s, a) - Y)^2 + xi_c (the method's ``critic_loss``)."""
    up.modules.critic_opt.zero_grad(set_to_none=True)
    loss = up.cfg.method.critic_loss(up, b, a, y)
    if loss.grad_norm is not None:  # a critic of the method's own, stepped by it
        return CriticStep(loss, loss.grad_norm)
    return CriticStep(loss, up.apply_gradients("critic"))


@torch.no_grad()
def bandit_reward(up: Learner, b: Batch, a: torch.Tensor, target: ParTarget) -> BanditReward:
    """r_par = w Q_1(s', a'(k)), w = sigmoid(-u T) + 0.5 (or the configured reward form)."""
    cfg, nets = up.cfg, up.nets
    q_next = nets.critic(b.next_state, target.a_next)  # (E, B)
    u = (
        q_next.std(dim=0, unbiased=False)
        if cfg.ensemble > 1
        else torch.zeros(b.size, device=up.device)
    )
    w = losses.uncertainty_weight(u, cfg.temperature)
    novelty = None
    if nets.coverage is not None:
        with torch.enable_grad():
            novelty = coverage_step(up, b, a, target.a_next)
    r_par = losses.bandit_reward(
        q_next[0],
        u,
        cfg.temperature,
        weighted=cfg.method.uncertainty_weight,
        form=cfg.bandit_reward,
        beta=cfg.lcb_beta,
        novelty=novelty,
        price=cfg.coverage_price,
        q_mean=q_next.mean(dim=0)
        if cfg.bandit_reward in ("lower-confidence", "coverage-priced")
        else None,
    )
    return BanditReward(u, w, r_par, novelty)


def coverage_step(up: Learner, b: Batch, a: torch.Tensor, a_next: torch.Tensor) -> torch.Tensor:
    """One step of the coverage model on the batch's (s, a), then the relative novelty
    (B,) of the targets' (s', a'(k)) under the updated model (``coverage-priced``)."""
    cov = up.nets.coverage
    up.modules.coverage_opt.zero_grad(set_to_none=True)
    err_data = cov.error(b.state, a)  # (B,)
    err_data.mean().backward()
    up.apply_gradients("coverage")
    with torch.no_grad():
        return losses.relative_novelty(cov.error(b.next_state, a_next), err_data.detach())


def actor_step(up: Learner, b: Batch, a: torch.Tensor) -> ActorStep:
    """Each agent maximises Q_1(s, a_i = pi_i(o_i), a_-i from the dataset) (the method's
    ``actor_loss``)."""
    up.modules.actor_opt.zero_grad(set_to_none=True)
    loss, saturation = up.cfg.method.actor_loss(up, b, a)
    loss.backward()
    return ActorStep(loss.detach(), up.apply_gradients("actor"), saturation)


def move_targets(up: Learner) -> None:
    """After the actors' step: the target actors, and the target critic unless it moves
    after every critic step (``target_update``), by Polyak with ``tau``."""
    nets, cfg = up.nets, up.cfg
    polyak(nets.actor_target, nets.actor, cfg.tau)
    if cfg.target_update == "with-actor":
        polyak(nets.critic_target, nets.critic, cfg.tau)


def polyak(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau online."""
    torch._foreach_lerp_(list(target.parameters()), [p.detach() for p in online.parameters()], tau)


def par_step(up: Learner, b: Batch, target: ParTarget, reward: BanditReward) -> ParStep:
    """PPO on the contextual bandit over k (context s'), once the warm-up is over; every
    ``par_every``-th update, on ``par_rows`` random rows (Algorithm 1: every update, every
    row)."""
    cfg = up.cfg
    since = up.num_updates - cfg.par_warmup_updates
    if not (cfg.method.par_policy and since >= 0 and since % cfg.par_every == 0):
        nan = torch.full((), float("nan"), device=up.device)
        return ParStep(nan, nan, nan, trained=False)
    rows = (b.next_state, target.k, target.logp_old, reward.r_par, b.has_next, target.order)
    if 0 < cfg.par_rows < b.size:
        pick = torch.randperm(b.size, generator=up.gen, device=up.device)[: cfg.par_rows]
        rows = tuple(None if x is None else x[pick] for x in rows)
    pg, v, clip = up.path.par_step(*rows, lambda: up.apply_gradients("par"))
    return ParStep(pg.detach(), v.detach(), clip.detach(), trained=True)


class PlainPath:
    """The costly functions stated plainly on autograd: the specification of ``FastPath``
    (``core.speed``) and a working path without it (``implementation: plain``)."""

    name = "plain"

    def __init__(self, up: Learner):
        self.up = up

    def critic_backward(self, b: Batch, a: torch.Tensor, y: torch.Tensor) -> CriticGrad:
        """The critic loss, one expression: TD + alpha sum_j mean_b sum_i lambda_i
        (LSE_i,j - Q_j(s, a))."""
        up, cfg = self.up, self.up.cfg
        q = up.nets.critic(b.state, a)  # (E, B)
        td = losses.critic_td_loss(q, y, bootstrap_rows(up, q))
        q_data = up.cf_weights.sum() * q.mean(dim=1).sum()
        cf = (
            counterfactual_term(cfg, up.spec, up.nets, b, a, up.gen, up.cf_weights, up.box)
            if cfg.effective_alpha
            else torch.zeros((), device=up.device)
        )
        penalty = cfg.effective_alpha * (cf - q_data)
        (td + penalty).backward()
        return CriticGrad(q.detach(), td.detach(), penalty.detach())

    def every_k_target_q(self, s_next: torch.Tensor, a_next_all: torch.Tensor) -> torch.Tensor:
        """Target Q of the n joint actions per next state: (n, B, n, A) -> (n, E, B)."""
        n, B = a_next_all.shape[:2]
        q = self.up.nets.critic_target(s_next.repeat(n, 1), a_next_all.reshape(n * B, n, -1))
        return q.reshape(-1, n, B).transpose(0, 1)

    def par_step(self, context, k, logp_old, r_par, valid, order, step):
        up = self.up
        return par_ppo_epochs(
            up.nets.par, up.modules.par_opt, context, k, logp_old, r_par, valid, up.cfg, step, order
        )


def par_ppo_epochs(
    par: PARPolicy,
    opt: torch.optim.Optimizer,
    context: torch.Tensor,
    k: torch.Tensor,
    logp_old: torch.Tensor,
    r_par: torch.Tensor,
    valid: torch.Tensor | None,
    cfg: CoreConfig,
    step: Callable[[], object] | None = None,
    order: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PPO on the contextual bandit over k, plus the value baseline: ``ppo_epochs``
    full-batch epochs of the clipped surrogate, the value loss and the entropy bonus.
    context (B, S) = s'; k (B,) in 1..n; logp_old (B,); r_par (B,); valid (B,) rows whose
    k was drawn from pi_par. No transitions, so no GAE or discounting: A = r_par -
    V_par(s'), normalised over the batch. ``order`` (``par_agents: scored``): the action
    is (k, the subset) and its log-probability adds the Plackett-Luce term of the agent
    scores. ``step`` applies the gradients (default ``opt.step``). Returns the last
    epoch's (policy loss, value loss, clip fraction)."""
    with torch.no_grad():
        x = par.features(context)  # normalised once, not twice per epoch
        adv = r_par - par.v(context, x)
        if cfg.normalize_advantage:
            adv = losses.normalise_advantage(adv, valid)
    for _ in range(cfg.ppo_epochs):
        logits, scores = par.logits_and_scores(context, x)
        logp = torch.log_softmax(logits, -1).gather(1, (k - 1)[:, None])[:, 0]
        if order is not None:
            logp = logp + par_math.plackett_luce_logp(scores, order, k)
        pg_loss, clip_frac = losses.ppo_clip_loss(logp, logp_old, adv, cfg.ppo_clip, valid)
        v_loss = losses.value_loss(par.v(context, x), r_par, valid)
        entropy = losses.masked_mean(losses.categorical_entropy(logits), valid)
        loss = pg_loss + v_loss - cfg.par_entropy * entropy
        if order is not None and cfg.par_score_reg:
            loss = loss + cfg.par_score_reg * losses.masked_mean(
                scores.var(1, unbiased=False), valid
            )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        step() if step is not None else opt.step()
    return pg_loss.detach(), v_loss.detach(), clip_frac.detach()


def behaviour_cloning_update(up: Learner, b: Batch) -> UpdateResult:
    """Method ``bc``: every update one actor step on behaviour cloning of each agent's
    logged actions (squared error on the tanh scale; discrete: their NLL). No critic, no
    targets, no PAR policy: their metrics are NaN."""
    nets, n = up.nets, up.spec.n_agents
    nan = torch.full((), float("nan"), device=up.device)
    up.modules.actor_opt.zero_grad(set_to_none=True)
    if up.spec.discrete:
        logp = torch.log_softmax(nets.actor(b.obs, b.legal), -1)  # (B, n, K)
        loss, saturation = losses.bc_loss_discrete(logp, b.actions), nan
    else:
        act, pre = nets.actor(b.obs)  # (B, n, A)
        data = losses.unit_actions(b.actions, *up.box)
        loss = losses.bc_loss_continuous(torch.tanh(pre), data, up.box.mask)
        saturation = losses.action_saturation(pre, up.box.mask)
    loss.backward()
    norm = up.apply_gradients("actor")
    res = UpdateResult(
        update=up.num_updates,
        critic=CriticPhase(
            td=nan,
            penalty=nan,
            q_mean=nan,
            q_min=nan,
            q_max=nan,
            target_mean=nan,
            grad_norm=nan,
            used=False,
        ),
        actor=ActorPhase(updated=True, loss=loss.detach(), grad_norm=norm, saturation=saturation),
        par=ParPhase(
            policy_loss=nan,
            value_loss=nan,
            entropy=nan,
            clip_frac=nan,
            expected_k=nan,
            u_q=nan,
            r_par=nan,
            w=nan,
            used=False,
        ),
        target=TargetPhase(
            mean_k=nan, k_hist=torch.zeros(n, device=up.device), evals_per_transition=0
        ),
    )
    up.num_updates += 1
    return res


@torch.no_grad()
def summarise(
    up: Learner,
    b: Batch,
    target: ParTarget,
    critic: CriticStep,
    reward: BanditReward,
    actor: ActorStep | None,
    par: ParStep,
) -> UpdateResult:
    """The update's metrics, left on the device (no host sync)."""
    n, nets = up.spec.n_agents, up.nets
    nan = torch.full((), float("nan"), device=up.device)
    if up.cfg.method.par_policy:
        probs = torch.softmax(nets.par.logits(b.next_state), -1)  # (B, n)
        ks = torch.arange(1, n + 1, device=up.device, dtype=torch.float32)
        expected_k = (probs * ks).sum(-1).mean()
        par_entropy = losses.categorical_entropy(torch.log(probs.clamp_min(1e-12))).mean()
    else:
        expected_k, par_entropy = target.mask.sum(-1).float().mean(), nan
    k_used = target.mask.sum(-1).float()  # (B,) agents actually replaced
    ks_all = torch.arange(1, n + 1, device=up.device)
    hist = (k_used[:, None] == ks_all).float().mean(0)  # deterministic on any device
    u_mean = reward.u.mean()
    if target.spacql_w is not None:
        # SPaCQL uses every k at once: its "distribution over k" is the weights w_k; its
        # uncertainty is per k (spacql/u_k*), not that of the k = n subset alone
        hist = target.spacql_w.mean(0)
        k_used = (target.spacql_w * ks_all).sum(-1)
        expected_k, u_mean = k_used.mean(), nan
    q = critic.loss.q
    return UpdateResult(
        update=up.num_updates,
        critic=CriticPhase(
            td=critic.loss.td,
            penalty=critic.loss.penalty,
            q_mean=q.mean(),
            q_min=q.min(),
            q_max=q.max(),
            target_mean=target.y.mean(),
            grad_norm=critic.grad_norm,
        ),
        actor=ActorPhase(
            updated=actor is not None,
            loss=nan if actor is None else actor.loss,
            grad_norm=nan if actor is None else actor.grad_norm,
            saturation=nan if actor is None else actor.saturation,
        ),
        par=ParPhase(
            policy_loss=par.policy_loss,
            value_loss=par.value_loss,
            entropy=par_entropy,
            clip_frac=par.clip_frac,
            expected_k=expected_k,
            u_q=u_mean,
            r_par=reward.r_par.mean(),
            w=reward.w.mean(),
            used=par.trained,
            novelty=None if reward.novelty is None else reward.novelty.mean(),
        ),
        target=TargetPhase(
            mean_k=k_used.mean(),
            k_hist=hist,
            evals_per_transition=target.target_evals,
            u_per_k=None if target.spacql_u is None else target.spacql_u.mean(1),
        ),
    )
