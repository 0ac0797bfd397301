"""The paper's baselines that change the critic's or the actors' loss, in the same update
(``core.algorithm``): each is a ``Variant`` whose ``critic_loss`` or ``actor_loss`` is its
own, stated plainly on autograd (docs/algorithm.md, "Baselines").

- ``JointCQL`` (MACQL): CQL's penalty over the joint action, logsumexp over sampled
  joint actions, the penalty CFCQL's counterfactual one is set against.
- ``OMAR`` (Pan et al., 2022): CFCQL's critic; each actor imitates the best of its own
  action and the best one a zeroth-order search finds around the data's other agents,
  mixed with -Q_1 by ``omar_coe``.
- ``AWAC`` (discrete, CFCQL's form): each agent's expected next value under its own
  policy as the target, no penalty; each agent's categorical actor maximises the data
  actions' log-likelihood weighted by exp(beta A_i), A_i its counterfactual advantage
  under the target critic.
- ``IQL`` (implicit Q-learning, multi-agent form): V(s) fits an expectile of the target
  critic at the data's joint action, Q fits r + gamma V(s'), and each decentralised
  actor is extracted by advantage-weighted regression on the data's actions; no target
  actors and no action outside the data is ever evaluated.
- ``MAICQ`` (Yang et al., 2021; discrete): a factorised critic of its own (per-agent
  utilities, a QMIX mixer), its target the data's next joint action weighted by the
  implicit constraint's batch softmax, and actors by the same softmax over each agent's
  advantage, scaled by the mixer's per-agent coefficient; one-step form of ICQ's code.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from plcql_ray.core import losses
from plcql_ray.core import par as par_math
from plcql_ray.core.batch import Batch, encode_actions
from plcql_ray.core.mixing import FactorisedCritic
from plcql_ray.core.penalty import candidates
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.variants import (
    CriticGrad,
    Learner,
    ParTarget,
    Variant,
    bootstrap_rows,
    next_policy_actions,
)

EXP_ADV_MAX = 100.0  # AWAC's (and IQL's) cap on the advantage weight exp(beta A)


# ---- MACQL: the joint-action penalty -------------------------------------------------------
def joint_samples(up: Learner, b: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """M' joint actions per transition, encoded for the critic, and their log densities:
    (B, M', n, A), (B, M'). Continuous: the counterfactual penalty's samples
    (``penalty.candidates``: uniform in the box, plus around the policy under
    ``uniform+policy``), sample m of every agent taken together (independent draws, so
    the joint log density is the agents' sum). Discrete: M joint actions, each agent's
    action uniform over its legal ones."""
    cfg, spec = up.cfg, up.spec
    if not spec.discrete:
        cand, logd = candidates(cfg, spec, up.nets, b, up.gen, up.box)  # (n, B, M', A)
        joint = cand.permute(1, 2, 0, 3)  # (B, M', n, A)
        if isinstance(logd, float):
            return joint, torch.full(joint.shape[:2], logd, device=joint.device)
        return joint, logd.sum(0)
    M = cfg.cql_samples
    legal = b.legal | ~b.legal.any(dim=-1, keepdim=True)  # (B, n, K); none legal: all
    logits = torch.zeros(legal.shape, device=legal.device).masked_fill(~legal, float("-inf"))
    idx = par_math.sample_categorical(logits[:, None].expand(b.size, M, *legal.shape[1:]), up.gen)
    logd = -legal.sum(-1).float().log().sum(-1)  # (B,): uniform over each agent's legal actions
    return encode_actions(idx, spec), logd[:, None].expand(b.size, M)


def joint_logsumexp(
    q_joint: torch.Tensor, log_density: torch.Tensor, temperature: float = 1.0
) -> torch.Tensor:
    """[CQL over the joint action] T logsumexp_m ((Q_j(s, a^m) - log mu(a^m)) / T).
    q_joint (E, B, M), log_density (B, M) -> (E, B)."""
    return temperature * torch.logsumexp((q_joint - log_density) / temperature, dim=-1)


@dataclass(frozen=True)
class JointCQL(Variant):
    """MACQL: TD + alpha sum_j mean_b (LSE_j(s) - Q_j(s, a)), the logsumexp over sampled
    joint actions (every agent's action drawn at once), CFCQL's own MACQL baseline."""

    default_ensemble: int = 2
    fast_path: bool = False

    def problems(self, cfg) -> list[str]:
        if cfg.penalty_form != "logsumexp":
            return ["penalty_form: macql's penalty is the logsumexp (CQL(H)), not 'expectation'"]
        return []

    def critic_loss(self, up: Learner, b: Batch, a: torch.Tensor, y: torch.Tensor) -> CriticGrad:
        cfg = up.cfg
        q = up.nets.critic(b.state, a)  # (E, B)
        td = losses.critic_td_loss(q, y, bootstrap_rows(up, q))
        joint, logd = joint_samples(up, b)  # (B, M', n, A), (B, M')
        B, M = joint.shape[:2]
        s_rep = b.state[:, None].expand(B, M, b.state.shape[-1]).reshape(B * M, -1)
        q_joint = up.nets.critic(s_rep, joint.reshape(B * M, *joint.shape[2:])).view(-1, B, M)
        lse = joint_logsumexp(q_joint.float(), logd, cfg.lse_temperature)  # (E, B)
        penalty = cfg.effective_alpha * (lse - q).mean(dim=1).sum()
        (td + penalty).backward()
        return CriticGrad(q.detach(), td.detach(), penalty.detach())


# ---- OMAR: actor rectification by a zeroth-order search ------------------------------------
@torch.no_grad()
def omar_search(
    q_fn, pi_unit: torch.Tensor, mask: torch.Tensor, cfg, gen: torch.Generator
) -> torch.Tensor:
    """OMAR's search for each agent's action (MPE form of its code), on the tanh scale:
    ``omar_iters`` rounds of ``omar_samples`` Gaussian samples (mean 0, std
    ``omar_sigma`` in the first round, clamped to [-1, 1]), the mean refitted to their
    softmax(Q)-weighted mean and the std to their spread about it; then the better (by
    Q) of the last round's best sample and the policy's own action.

    q_fn(cand (n, B, X, A) on the tanh scale) -> Q_1 (n, B, X), agent i's action replaced,
    the others the data's; pi_unit (B, n, A) the actors' actions on the tanh scale;
    mask (n, A) true dims. -> (B, n, A) the rectified actions."""
    B, n, A = pi_unit.shape
    M = cfg.omar_samples
    m = mask[:, None, None]  # (n, 1, 1, A)
    mu = torch.zeros((n, B, A), device=pi_unit.device)
    sigma = torch.full((n, B, A), float(cfg.omar_sigma), device=pi_unit.device)
    for _ in range(cfg.omar_iters):
        eps = torch.randn((n, B, M, A), generator=gen, device=pi_unit.device)
        samples = ((mu[:, :, None] + sigma[:, :, None] * eps).clamp(-1.0, 1.0)) * m
        q = q_fn(samples)  # (n, B, M)
        w = torch.softmax(q, dim=-1)[..., None]  # exp(Q - max Q), normalised
        mu = (w * samples).sum(dim=2)
        sigma = (samples - mu[:, :, None]).pow(2).mean(dim=2).sqrt()
    top = samples.gather(2, q.argmax(-1)[..., None, None].expand(n, B, 1, A))[:, :, 0]
    pi_t = pi_unit.transpose(0, 1)  # (n, B, A)
    q_pi = q_fn(pi_t[:, :, None])[..., 0]  # (n, B)
    better = (q.max(-1).values > q_pi)[..., None]
    return torch.where(better, top, pi_t).transpose(0, 1)


def omar_actor_loss(
    q_pi: torch.Tensor,
    tanh_pi: torch.Tensor,
    target_unit: torch.Tensor,
    mask: torch.Tensor,
    coe: float,
    reg: float,
) -> torch.Tensor:
    """[OMAR's actor loss] coe mean_{b,i,d} (pi - a*)^2 - (1 - coe) mean_{i,b} Q_1(s, pi_i,
    a_-i) + reg sum_i mean_{b,d} pi_i^2, on the tanh scale over true dims.
    q_pi (n, B); tanh_pi, target_unit (B, n, A); mask (n, A)."""
    B = tanh_pi.shape[0]
    dims = mask.sum(-1).clamp_min(1.0)  # (n,)
    mimic = ((tanh_pi - target_unit).pow(2) * mask).sum(dim=(0, 2)) / (B * dims)  # (n,)
    square = (tanh_pi.pow(2) * mask).sum(dim=(0, 2)) / (B * dims)  # (n,)
    return coe * mimic.mean() - (1.0 - coe) * q_pi.mean() + reg * square.sum()


@dataclass(frozen=True)
class OMAR(Variant):
    """OMAR: CFCQL's counterfactual critic (OMAR's per-agent CQL, here on the centralised
    critic: agent i's action sampled, the others the data's) and OMAR's actor: imitate
    the rectified action ``omar_search`` finds, mixed with -Q_1 (``omar_coe``)."""

    default_ensemble: int = 2
    action_kinds: tuple[str, ...] = ("continuous",)
    # OMAR's code: the actors step after every critic step, the TD target takes the
    # target actors' actions without smoothing
    settings: tuple = (("policy_delay", 1), ("target_noise", 0.0))

    def actor_loss(
        self, up: Learner, b: Batch, a: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        nets, cfg, (low, high, mask) = up.nets, up.cfg, up.box
        first = slice(0, 1)
        act, pre = nets.actor(b.obs)  # (B, n, A) in the box; pre-tanh
        tanh_pi = torch.tanh(pre) * mask
        half, mid = (high - low) / 2, (high + low) / 2

        def q_fn(unit: torch.Tensor) -> torch.Tensor:  # (n, B, X, A) tanh scale -> (n, B, X)
            box = (mid[:, None, None] + half[:, None, None] * unit) * mask[:, None, None]
            return nets.critic.counterfactual(b.state, a, box, first, detach=True)[0]

        best = omar_search(q_fn, tanh_pi.detach(), mask, cfg, up.gen)  # (B, n, A)
        q_pi = nets.critic.counterfactual(
            b.state, a, act.transpose(0, 1).unsqueeze(2), first, detach=True
        )[0, :, :, 0]  # (n, B), the gradient reaches the actors through act
        loss = omar_actor_loss(q_pi, tanh_pi, best, mask, cfg.omar_coe, cfg.actor_reg)
        return loss, losses.action_saturation(pre, mask)


# ---- AWAC: advantage-weighted categorical actors --------------------------------------------
def awac_actor_loss(
    logits: torch.Tensor, q_all: torch.Tensor, actions: torch.Tensor, beta: float
) -> torch.Tensor:
    """[AWAC] -mean_{b,i} min(exp(beta A_i), 100) log pi_i(a_i | o_i), A_i = Q(s, a) -
    sum_k pi_i(k | o_i) Q(s, k, a_-i) (pi detached). logits (B, n, K) masked (-inf
    illegal); q_all (n, B, K) Q with agent i's action set to each k, the others the data's;
    actions (B, n) int."""
    logp = torch.log_softmax(logits, dim=-1)  # (B, n, K)
    q = q_all.transpose(0, 1)  # (B, n, K)
    with torch.no_grad():
        p = logp.exp()
        v = (p * q.masked_fill(~torch.isfinite(logits), 0.0)).sum(-1)  # (B, n)
        adv = q.gather(-1, actions[..., None])[..., 0] - v
        weight = torch.exp(beta * adv).clamp(max=EXP_ADV_MAX)
    return -(weight * logp.gather(-1, actions[..., None])[..., 0]).mean()


def expected_sarsa_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    q_cf: torch.Tensor,
    logits: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """[CFCQL's discrete AWAC target, on the centralised critic] Y = r + gamma (1 - d)
    mean_i sum_c pi_i(c | o_i') Qbar(s', c, a'_-i): each agent's expected next value
    under its own policy, the others' next actions the data's, averaged over the agents
    (regressing Q(s, a) on each agent's target is regressing it on their mean). q_cf
    (n, B, K) the target critic with agent i's next action set to each c (the twin's
    minimum); logits (B, n, K) the actors' at o' (-inf illegal)."""
    p = torch.softmax(logits, dim=-1).transpose(0, 1)  # (n, B, K)
    v = (p * q_cf.masked_fill(p == 0, 0.0)).sum(-1).mean(0)  # (B,)
    return reward + gamma * (1.0 - terminated) * v


@dataclass(frozen=True)
class AWAC(Variant):
    """AWAC (discrete), as CFCQL's AWAC baseline: twin critic without a penalty, its
    target ``expected_sarsa_target``; the actors by advantage-weighted likelihood of the
    data's actions (``awr_beta``), A_i from the twin target critic's minimum with agent
    i's action varied."""

    default_ensemble: int = 2
    penalty: bool = False
    action_kinds: tuple[str, ...] = ("discrete",)
    # CFCQL's AWAC baseline: the actors step with every critic step, targets at rate
    # 0.005, learning rates 1e-3, gradient norms clipped at 10
    settings: tuple = (
        ("policy_delay", 1),
        ("tau", 0.005),
        ("critic_lr", 1e-3),
        ("actor_lr", 1e-3),
        ("max_grad_norm", 10.0),
    )

    @torch.no_grad()
    def target(self, up: Learner, b: Batch) -> ParTarget:
        n, B, nets = up.spec.n_agents, b.size, up.nets
        # a'_-i the data's; where no next action was logged, the target actors' sample
        logged = encode_actions(b.next_actions, up.spec)
        a_next = torch.where(b.has_next[:, None, None], logged, next_policy_actions(up, b))
        q_cf = nets.critic_target.counterfactual_onehot(b.next_state, a_next).min(0).values
        logits = nets.actor(b.next_obs, b.next_legal)  # (B, n, K), the online actors
        y = expected_sarsa_target(
            b.reward * up.reward_scale, b.terminated, q_cf, logits, up.cfg.gamma
        )
        k = torch.full((B,), n, device=up.device, dtype=torch.int64)
        mask = torch.ones((B, n), dtype=torch.bool, device=up.device)
        return ParTarget(k, None, mask, a_next, y, 1)

    def actor_loss(
        self, up: Learner, b: Batch, a: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        logits = up.nets.actor(b.obs, b.legal)  # (B, n, K)
        with torch.no_grad():
            q_all = up.nets.critic_target.counterfactual_onehot(b.state, a).min(0).values
        loss = awac_actor_loss(logits, q_all, b.actions, up.cfg.awr_beta)
        return loss, torch.full((), float("nan"), device=up.device)


# ---- IQL: expectile value, advantage-weighted extraction ------------------------------------
def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """[IQL] mean |tau - 1(u < 0)| u^2, u = Qbar(s, a) - V(s): fitted by V, the tau-expectile
    of Qbar at each state (tau 0.5: the mean)."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff.pow(2)).mean()


def awr_weights(adv: torch.Tensor, beta: float) -> torch.Tensor:
    """Advantage weights min(exp(beta A), 100), no gradient."""
    return torch.exp(beta * adv.detach()).clamp(max=EXP_ADV_MAX)


@dataclass(frozen=True)
class IQL(Variant):
    """IQL, centralised critic and value, decentralised actors. Its V(s) is the value head
    of the learner's PAR module (``nets.par.v``, trained by the PAR optimiser), which
    IQL, having no PAR policy, does not otherwise use: the checkpoint carries it as it
    is. Step 1: Y = r + gamma (1 - done) V(s'); step 2: TD on Q, then one expectile step
    of V on min_j Qbar_j(s, a) (reported as ``losses/penalty``); step 4: advantage-
    weighted regression of each actor on the data's action, A = min_j Qbar_j(s, a) -
    V(s) shared by the agents (continuous: squared error on the tanh scale; discrete:
    negative log-likelihood)."""

    default_ensemble: int = 2
    penalty: bool = False
    fast_path: bool = False
    # IQL's published settings: actors every critic step, targets at rate 0.005
    settings: tuple = (("policy_delay", 1), ("tau", 0.005))

    @torch.no_grad()
    def target(self, up: Learner, b: Batch) -> ParTarget:
        n, B = up.spec.n_agents, b.size
        v_next = up.nets.par.v(b.next_state)  # (B,)
        y = b.reward * up.reward_scale + up.cfg.gamma * (1.0 - b.terminated) * v_next
        k = torch.full((B,), n, device=up.device, dtype=torch.int64)
        mask = torch.ones((B, n), dtype=torch.bool, device=up.device)
        # a'(k): the logged next actions (only the diagnostics read it; Y needs no a')
        return ParTarget(k, None, mask, encode_actions(b.next_actions, up.spec), y, 0)

    def critic_loss(self, up: Learner, b: Batch, a: torch.Tensor, y: torch.Tensor) -> CriticGrad:
        q = up.nets.critic(b.state, a)  # (E, B)
        td = losses.critic_td_loss(q, y, bootstrap_rows(up, q))
        td.backward()
        with torch.no_grad():
            q_t = up.nets.critic_target(b.state, a).min(dim=0).values  # (B,)
        up.modules.par_opt.zero_grad(set_to_none=True)
        v_loss = expectile_loss(q_t - up.nets.par.v(b.state), up.cfg.iql_expectile)
        v_loss.backward()
        up.apply_gradients("par")
        return CriticGrad(q.detach(), td.detach(), v_loss.detach())

    def actor_loss(
        self, up: Learner, b: Batch, a: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        nets = up.nets
        with torch.no_grad():
            adv = nets.critic_target(b.state, a).min(dim=0).values - nets.par.v(b.state)
            w = awr_weights(adv, up.cfg.awr_beta)  # (B,)
        if up.spec.discrete:
            logp = torch.log_softmax(nets.actor(b.obs, b.legal), -1)  # (B, n, K)
            nll = -logp.gather(-1, b.actions[..., None])[..., 0]  # (B, n)
            return (w[:, None] * nll).mean(), torch.full((), float("nan"), device=up.device)
        low, high, mask = up.box
        _, pre = nets.actor(b.obs)
        data = losses.unit_actions(b.actions, low, high, mask)
        err = ((torch.tanh(pre) - data).pow(2) * mask).sum(-1) / mask.sum(-1).clamp_min(1.0)
        return (w[:, None] * err).mean(), losses.action_saturation(pre, mask)


# ---- MAICQ: the implicit constraint, a factorised critic -----------------------------------
def implicit_weights(x: torch.Tensor, beta: float) -> torch.Tensor:
    """[ICQ] B softmax_b(x_b / beta) over the batch (dim 0): exp(x / beta) / Z with Z
    estimated by the batch's mean, so the weights average 1; no gradient."""
    x = x.detach()
    return x.shape[0] * torch.softmax(x / beta, dim=0)


def maicq_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    q_next: torch.Tensor,
    gamma: float,
    beta: float,
) -> torch.Tensor:
    """[MAICQ's critic target, one step] Y = r + gamma (1 - d) w Q_tot'(s', a'), a' the
    data's next joint action, w = ``implicit_weights(Q_tot', beta)``. (B,) each."""
    return reward + gamma * (1.0 - terminated) * implicit_weights(q_next, beta) * q_next


def maicq_actor_loss(
    logits: torch.Tensor,
    q: torch.Tensor,
    actions: torch.Tensor,
    coe: torch.Tensor,
    beta: float,
) -> torch.Tensor:
    """[MAICQ's actors] -mean_{b,i} k_i(s) w_i log pi_i(a_i | o_i), w_i =
    ``implicit_weights(A_i, beta)`` over the batch per agent, A_i = Q_i(a_i) - sum_c
    pi_i(c) Q_i(c) (pi and Q detached). logits (B, n, K) masked (-inf illegal); q (B, n,
    K) the utilities; actions (B, n) int; coe (B, n) the mixer's k."""
    logp = torch.log_softmax(logits, dim=-1)
    with torch.no_grad():
        p = logp.exp()
        baseline = (p * q.masked_fill(~torch.isfinite(logits), 0.0)).sum(-1)  # (B, n)
        adv = q.gather(-1, actions[..., None])[..., 0] - baseline
        w = implicit_weights(adv, beta)
    return -(coe.detach() * w * logp.gather(-1, actions[..., None])[..., 0]).mean()


@dataclass(frozen=True)
class MAICQ(Variant):
    """MAICQ (discrete): the learner's Q ensemble is not trained; the factorised critic
    (``mixing.FactorisedCritic``: utilities Q_i(s, o_i, .) and a QMIX mixer) fits
    ``maicq_target`` by squared error, its target copied every ``maicq_target_every``
    critic steps; the actors minimise ``maicq_actor_loss``. No action outside the data
    is evaluated by the critic's target. ICQ's code trains on episodes with TD(lambda)
    and RMSprop; here one-step targets from transitions, and Adam."""

    default_ensemble: int = 1  # the Q ensemble is not trained
    penalty: bool = False
    fast_path: bool = False
    action_kinds: tuple[str, ...] = ("discrete",)
    # ICQ's code: the actors step with every critic step; learning rates 1e-4 (critic and
    # mixer) and 5e-4 (actors); gradient norms clipped at 10
    settings: tuple = (
        ("policy_delay", 1),
        ("critic_lr", 1e-4),
        ("actor_lr", 5e-4),
        ("max_grad_norm", 10.0),
    )

    def own_networks(self, spec: AgentSpec, cfg) -> FactorisedCritic:
        return FactorisedCritic(spec, tuple(cfg.maicq_hidden), cfg.mixer_embed)

    @torch.no_grad()
    def target(self, up: Learner, b: Batch) -> ParTarget:
        n, B = up.spec.n_agents, b.size
        mc: FactorisedCritic = up.nets.method_nets
        # a' the data's; where no next action was logged, the target actors' sample
        pi_next = next_policy_actions(up, b).argmax(-1)  # (B, n) from the one-hot
        a_next = torch.where(b.has_next[:, None], b.next_actions, pi_next)
        q_next = mc.q_tot(b.next_state, b.next_obs, a_next, target=True)  # (B,)
        y = maicq_target(
            b.reward * up.reward_scale, b.terminated, q_next, up.cfg.gamma, up.cfg.maicq_critic_beta
        )
        k = torch.full((B,), n, device=up.device, dtype=torch.int64)
        mask = torch.ones((B, n), dtype=torch.bool, device=up.device)
        return ParTarget(k, None, mask, encode_actions(a_next, up.spec), y, 1)

    def critic_loss(self, up: Learner, b: Batch, a: torch.Tensor, y: torch.Tensor) -> CriticGrad:
        mc: FactorisedCritic = up.nets.method_nets
        up.modules.method_opt.zero_grad(set_to_none=True)
        q_tot = mc.q_tot(b.state, b.obs, b.actions)  # (B,)
        td = (q_tot - y).pow(2).mean()
        td.backward()
        norm = up.apply_gradients("method")
        if (up.num_updates + 1) % up.cfg.maicq_target_every == 0:
            with torch.no_grad():
                for t, o in zip(mc.target.parameters(), mc.online.parameters()):
                    t.copy_(o)
        zero = torch.zeros((), device=up.device)
        return CriticGrad(q_tot.detach()[None], td.detach(), zero, norm)

    def actor_loss(
        self, up: Learner, b: Batch, a: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        mc: FactorisedCritic = up.nets.method_nets
        logits = up.nets.actor(b.obs, b.legal)  # (B, n, K)
        with torch.no_grad():
            q = mc.utilities(b.state, b.obs)  # (B, n, K), the online critic
            coe = mc.k(b.state)
        loss = maicq_actor_loss(logits, q, b.actions, coe, up.cfg.maicq_actor_beta)
        return loss, torch.full((), float("nan"), device=up.device)
