"""The actors' objective (Algorithm 1 l.22, with the behaviour-regularised option) and
the per-agent gradient clipping of the actors."""

from __future__ import annotations

import torch
from torch import nn

from plcql_ray.core import losses
from plcql_ray.core.batch import Batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import PLCQLNetworks
from plcql_ray.core.spec import AgentSpec


def clip_grad_norm_per_group(params: list[nn.Parameter], max_norm: float | None) -> torch.Tensor:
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

    def __init__(
        self,
        cfg: CoreConfig,
        spec: AgentSpec,
        nets: PLCQLNetworks,
        device: torch.device,
        gen: torch.Generator,
    ):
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
            loss, _ = losses.actor_loss_discrete(
                logits,
                q1.transpose(0, 1),
                cfg.actor_entropy,
                bc=cfg.effective_actor_bc,
                data_actions=b.actions,
            )
            return loss, torch.full((), float("nan"), device=self.device)
        act, pre = nets.actor(b.obs)  # (B, n, A)
        cand = act.transpose(0, 1).unsqueeze(2)  # (n, B, 1, A)
        q1 = nets.critic.counterfactual(b.state, a_enc, cand, first, detach=True)  # (1,n,B,1)
        return (
            losses.actor_loss_continuous(
                q1[0, :, :, 0],
                pre,
                self.act_mask,
                cfg.actor_reg,
                cfg.actor_reg_on,
                bc=cfg.effective_actor_bc,
                data_unit=self._data_unit(b),
            ),
            losses.action_saturation(pre, self.act_mask),
        )

    def _data_unit(self, b: Batch) -> torch.Tensor | None:
        """The data's actions on the actors' tanh scale, for the behaviour-regularised
        actor (``actor_bc`` > 0); None otherwise."""
        if self.cfg.effective_actor_bc <= 0:
            return None
        return losses.unit_actions(b.actions, self.low, self.high, self.act_mask)

    def _sampled(self, b: Batch, a_enc: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor loss over m agents drawn per transition: unbiased for the mean over
        agents, with m critic rows per transition instead of n. The rows are grouped by
        agent as the sampled penalty's are (``losses.agent_rows``): every actor gets about
        m B / n rows at every actor update (none missed while B >= n)."""
        nets, cfg, n, B = self.nets, self.cfg, self.spec.n_agents, b.size
        first = slice(0, 1)
        rows = losses.agent_rows(n, m, B, self.gen, self.device)
        idx, agents = rows.idx, torch.arange(n, device=self.device)[:, None]
        s_rows, a_rows = b.state[idx], a_enc[idx]  # (n, R, S), (n, R, n, A)
        if self.spec.discrete:
            logits = nets.actor(b.obs, b.legal)[idx, agents]  # (n, R, K)
            with torch.no_grad():
                stats = (
                    nets.critic.stats_rows(s_rows, a_rows, None, valid=rows.weight > 0)
                    if nets.critic.uses_batch_stats
                    else None
                )
                q1 = nets.critic.counterfactual_rows(s_rows, a_rows, None, first, stats=stats)[0]
            loss, _ = losses.actor_loss_discrete(
                logits,
                q1,
                cfg.actor_entropy,
                rows.weight,
                bc=cfg.effective_actor_bc,
                data_actions=b.actions[idx, agents],
            )
            return loss, torch.full((), float("nan"), device=self.device)
        act, pre = nets.actor(b.obs)  # (B, n, A)
        cand = act[idx, agents].unsqueeze(2)  # (n, R, 1, A)
        stats = (
            nets.critic.stats_rows(s_rows, a_rows, cand, valid=rows.weight > 0)
            if nets.critic.uses_batch_stats
            else None
        )  # padding slots excluded
        q1 = nets.critic.counterfactual_rows(s_rows, a_rows, cand, first, detach=True, stats=stats)
        return (
            losses.actor_loss_continuous(
                q1[0, :, :, 0],
                pre,
                self.act_mask,
                cfg.actor_reg,
                cfg.actor_reg_on,
                rows.weight,
                bc=cfg.effective_actor_bc,
                data_unit=self._data_unit(b),
            ),
            losses.action_saturation(pre, self.act_mask),
        )  # every agent's, on the batch
