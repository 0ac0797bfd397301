"""The update's steps besides the critic's: the actors' objective (Algorithm 1 l.22,
with the behaviour-regularised option), PPO on the PAR policy (l.19, 26-27), and the
per-agent gradient clipping of the actors."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from plcql_ray.core import losses as L
from plcql_ray.core import par as P
from plcql_ray.core.batch import Batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import PARPolicy, PLCQLNetworks
from plcql_ray.core.spec import AgentSpec


def par_ppo_update(par: PARPolicy, opt: torch.optim.Optimizer, context: torch.Tensor,
                   k: torch.Tensor, logp_old: torch.Tensor, r_par: torch.Tensor,
                   valid: torch.Tensor | None, cfg: CoreConfig,
                   step: Callable[[], None] | None = None,
                   order: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """[PLCQL Alg. 1 l.19, 26-27] PPO on the contextual bandit over k, plus the value baseline.

    context (B, S) = s'; k (B,) in 1..n; logp_old (B,); r_par (B,) bandit reward; valid
    (B,) rows whose k was drawn from pi_par. No transitions, so no GAE or discounting:
    A = r_par - V_par(s'), normalised over the batch; ``ppo_epochs`` full-batch epochs of
    the clipped surrogate, the value loss and the entropy bonus. Returns the last epoch's
    (policy loss, value loss, clip fraction), detached. ``order`` (B, n) (``par_agents:
    scored``): the replaced subset's draw order; the action is then (k, that subset) and
    its log-probability adds the Plackett-Luce term of the agent scores (``core.par``),
    and ``par_score_reg`` times the scores' variance over agents joins the loss.

    The same math as ``par_ppo_update_reference`` (autograd), written out: both heads are
    tanh MLPs, so each epoch is their forward pass, the losses' gradients at the outputs
    in closed form and the backward matmuls, with no autograd graph; the gradients go to
    ``.grad`` and ``step`` (the optimiser, after any all-reduce) applies them.
    """
    pol = [m for m in par.policy.net if isinstance(m, nn.Linear)]
    val = [m for m in par.value.net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        x = par.features(context)  # normalised once, not twice per epoch
        B = x.shape[0]
        m = torch.ones(B, dtype=x.dtype, device=x.device) if valid is None else \
            valid.to(x.dtype)
        scale = m / m.sum().clamp_min(1.0)  # d masked_mean / d row
        hv = _mlp_forward(val, x)
        adv = r_par - hv[-1][:, 0]
        if cfg.normalize_advantage:
            adv = L.normalise_advantage(adv, valid)
        adv_scaled, adv_pos = adv * scale, adv >= 0
        onehot = torch.zeros(B, par.n_agents, dtype=x.dtype, device=x.device)
        onehot.scatter_(1, (k - 1)[:, None], 1.0)
        lo, hi = 1.0 - cfg.ppo_clip, 1.0 + cfg.ppo_clip
        for epoch in range(cfg.ppo_epochs):
            last = epoch == cfg.ppo_epochs - 1
            hp = _mlp_forward(pol, x)
            if epoch:
                hv = _mlp_forward(val, x)
            logits, v = hp[-1][:, :par.n_agents], hv[-1][:, 0]
            logp_all = torch.log_softmax(logits, -1)
            p = logp_all.exp()
            logp = (logp_all * onehot).sum(-1)
            if order is not None:
                scores = hp[-1][:, par.n_agents:]
                logp_pl, g_pl = P.plackett_luce_logp_and_grad(scores, order, k)
                logp = logp + logp_pl
            ratio = torch.exp(logp - logp_old)
            v_err = v - r_par
            if last:  # the losses returned (the gradients below need none of them)
                surr = torch.minimum(ratio * adv, ratio.clamp(lo, hi) * adv)
                pg_loss = -(surr * scale).sum()
                clip_frac = (((ratio - 1.0).abs() > cfg.ppo_clip).to(x.dtype) * scale).sum()
                v_loss = (v_err * v_err * scale).sum()
            # d pg / d logp: -A rho where the unclipped term is the minimum (ties count
            # whole, as minimum's and clamp's gradients add up there), else 0
            flows = torch.where(adv_pos, ratio <= hi, ratio >= lo)
            g_logp = torch.where(flows, -(ratio * adv_scaled), 0.0)
            g_logits = g_logp[:, None] * (onehot - p)
            if cfg.par_entropy:
                ent = -(p * logp_all).sum(-1)
                g_logits += (cfg.par_entropy * scale)[:, None] * p * (logp_all + ent[:, None])
            if order is not None:
                g_scores = g_logp[:, None] * g_pl
                if cfg.par_score_reg:  # d/ds of reg * masked_mean(var(s)), var over agents
                    centred = scores - scores.mean(1, keepdim=True)
                    g_scores = g_scores + (2.0 * cfg.par_score_reg / par.n_agents) * \
                        scale[:, None] * centred
                g_logits = torch.cat([g_logits, g_scores], 1)
            g_v = (2.0 * v_err * scale)[:, None]
            grads = _mlp_backward(pol, hp, g_logits) + _mlp_backward(val, hv, g_v)
            for lin_grads, mod in zip(grads, pol + val):
                mod.weight.grad, mod.bias.grad = lin_grads
            if step is not None:
                step()
            else:
                opt.step()
    return pg_loss, v_loss, clip_frac


def _mlp_forward(linears: list[nn.Linear], x: torch.Tensor) -> list[torch.Tensor]:
    """Inputs of every layer and the output: [x, h1, ..., out] (tanh between layers).

    tanh is computed as 2 sigmoid(2 z) - 1 (the same function to float rounding): torch's
    CPU tanh kernel takes about 3x as long as its sigmoid on these (B, 64) activations,
    and the PPO step runs 16 of them."""
    hs = [x]
    for i, lin in enumerate(linears):
        z = torch.addmm(lin.bias, hs[-1], lin.weight.t())
        hs.append(torch.sigmoid(z.mul_(2.0)).mul_(2.0).sub_(1.0) if i < len(linears) - 1
                  else z)
    return hs


def _mlp_backward(linears: list[nn.Linear], hs: list[torch.Tensor], g: torch.Tensor
                  ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(weight grad, bias grad) of each layer from the output gradient ``g``."""
    out: list[tuple[torch.Tensor, torch.Tensor]] = []
    for i in range(len(linears) - 1, -1, -1):
        out.append((g.t() @ hs[i], g.sum(0)))
        if i:
            g = (g @ linears[i].weight) * (1.0 - hs[i] * hs[i])
    return out[::-1]


def par_ppo_update_reference(par: PARPolicy, opt: torch.optim.Optimizer, context: torch.Tensor,
                   k: torch.Tensor, logp_old: torch.Tensor, r_par: torch.Tensor,
                   valid: torch.Tensor | None, cfg: CoreConfig,
                   step: Callable[[], None] | None = None,
                   order: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """[PLCQL Alg. 1 l.19, 26-27] PPO on the contextual bandit over k, plus the value
    baseline, through autograd: the reference ``par_ppo_update`` must equal.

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
        logits, scores = par.logits_and_scores(context, x)
        logp = torch.log_softmax(logits, -1).gather(1, (k - 1)[:, None])[:, 0]
        if order is not None:
            logp = logp + P.plackett_luce_logp(scores, order, k)
        pg_loss, clip_frac = L.ppo_clip_loss(logp, logp_old, adv, cfg.ppo_clip, valid)
        v_loss = L.value_loss(par.v(context, x), r_par, valid)
        ent = L.masked_mean(L.categorical_entropy(logits), valid)
        loss = pg_loss + v_loss - cfg.par_entropy * ent
        if order is not None and cfg.par_score_reg:
            loss = loss + cfg.par_score_reg * L.masked_mean(scores.var(1, unbiased=False),
                                                            valid)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        step() if step is not None else opt.step()
    return pg_loss.detach(), v_loss.detach(), clip_frac.detach()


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


class ActorObjective:
    """Each agent's actor loss on the critic's Q_1 (exact over agents, or m agents drawn
    per transition with ``actor_agents``); ``gen`` is the updater's training generator."""

    def __init__(self, cfg: CoreConfig, spec: AgentSpec, nets: PLCQLNetworks,
                 device: torch.device, gen: torch.Generator):
        self.cfg, self.spec, self.nets, self.device, self.gen = cfg, spec, nets, device, gen
        if not spec.discrete:
            self.low, self.high, self.act_mask = (x.to(device) for x in spec.bounds())

    def loss(self, b: Batch, a_enc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each agent maximises Q_1(s, a_i = pi_i(o_i), a_-i from the dataset). -> (loss,
        the fraction of the actors' action components at a bound on this batch; NaN on
        discrete tasks)."""
        nets, cfg = self.nets, self.cfg
        first = slice(0, 1)
        m = cfg.sampled_agents("actor_agents", self.spec.n_agents)
        if m is not None:
            return self._sampled(b, a_enc, m)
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

    def _sampled(self, b: Batch, a_enc: torch.Tensor, m: int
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
