"""The PAR policy's PPO step with its gradients in closed form (the speed path of
``core.algorithm.par_ppo_step``, the same math to float rounding)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from plcql_ray.core import losses
from plcql_ray.core import par as par_math
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import PARPolicy


def par_ppo_update(
    par: PARPolicy,
    opt: torch.optim.Optimizer,
    context: torch.Tensor,
    k: torch.Tensor,
    logp_old: torch.Tensor,
    r_par: torch.Tensor,
    valid: torch.Tensor | None,
    cfg: CoreConfig,
    step: Callable[[], None] | None = None,
    order: torch.Tensor | None = None,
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

    The same math as ``core.algorithm.par_ppo_step`` (autograd), written out: both heads are
    tanh MLPs, so each epoch is their forward pass, the losses' gradients at the outputs
    in closed form and the backward matmuls, with no autograd graph; the gradients go to
    ``.grad`` and ``step`` (the optimiser, after any all-reduce) applies them.
    """
    pol = [m for m in par.policy.net if isinstance(m, nn.Linear)]
    val = [m for m in par.value.net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        x = par.features(context)  # normalised once, not twice per epoch
        B = x.shape[0]
        m = torch.ones(B, dtype=x.dtype, device=x.device) if valid is None else valid.to(x.dtype)
        scale = m / m.sum().clamp_min(1.0)  # d masked_mean / d row
        hv = _mlp_forward(val, x)
        adv = r_par - hv[-1][:, 0]
        if cfg.normalize_advantage:
            adv = losses.normalise_advantage(adv, valid)
        adv_scaled, adv_pos = adv * scale, adv >= 0
        onehot = torch.zeros(B, par.n_agents, dtype=x.dtype, device=x.device)
        onehot.scatter_(1, (k - 1)[:, None], 1.0)
        lo, hi = 1.0 - cfg.ppo_clip, 1.0 + cfg.ppo_clip
        for epoch in range(cfg.ppo_epochs):
            last = epoch == cfg.ppo_epochs - 1
            hp = _mlp_forward(pol, x)
            if epoch:
                hv = _mlp_forward(val, x)
            logits, v = hp[-1][:, : par.n_agents], hv[-1][:, 0]
            logp_all = torch.log_softmax(logits, -1)
            p = logp_all.exp()
            logp = (logp_all * onehot).sum(-1)
            if order is not None:
                scores = hp[-1][:, par.n_agents :]
                logp_pl, g_pl = par_math.plackett_luce_logp_and_grad(scores, order, k)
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
                    g_scores = (
                        g_scores
                        + (2.0 * cfg.par_score_reg / par.n_agents) * scale[:, None] * centred
                    )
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

    tanh is computed as 2 sigmoid(2 z) - 1 (the same function to float rounding), since
    torch's CPU tanh kernel is slower than its sigmoid on these small activations
    (docs/performance.md)."""
    hs = [x]
    for i, lin in enumerate(linears):
        z = torch.addmm(lin.bias, hs[-1], lin.weight.t())
        hs.append(torch.sigmoid(z.mul_(2.0)).mul_(2.0).sub_(1.0) if i < len(linears) - 1 else z)
    return hs


def _mlp_backward(
    linears: list[nn.Linear], hs: list[torch.Tensor], g: torch.Tensor
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(weight grad, bias grad) of each layer from the output gradient ``g``."""
    out: list[tuple[torch.Tensor, torch.Tensor]] = []
    for i in range(len(linears) - 1, -1, -1):
        out.append((g.t() @ hs[i], g.sum(0)))
        if i:
            g = (g @ linears[i].weight) * (1.0 - hs[i] * hs[i])
    return out[::-1]
