"""Losses and targets of PLCQL and its baselines, as plain tensor functions.

Shapes: E ensemble members, B batch, n agents, M counterfactual samples, K discrete
actions. Each function names the equation it implements:
  [PLCQL]  Jin & Montana, "Learning Partial Action Replacement in Offline MARL", Alg. 1.
  [CFCQL]  Shao et al., "Counterfactual Conservative Q Learning for Offline MARL", eq. 4-6.
  [SPaCQL] the soft partial-action-replacement target with inverse-uncertainty weights.
The restatement the project implements is docs/algorithm.md.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch.nn import functional as F


def td_target(
    reward: torch.Tensor, terminated: torch.Tensor, q_next: torch.Tensor, gamma: float
) -> torch.Tensor:
    """[PLCQL Alg. 1 l.10] Y = r + gamma (1 - terminated) min_j Qbar_j(s', a'(k)).

    reward, terminated (B,); q_next (E, B) target-ensemble values -> Y (B,).
    """
    return reward + gamma * (1.0 - terminated) * q_next.min(dim=0).values


def spacql_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    q_next: torch.Tensor,
    gamma: float,
    eps: float = 1e-6,
) -> tuple[torch.Tensor, torch.Tensor]:
    """[SPaCQL] Y = r + gamma (1 - term) sum_k w_k min_j Qbar_j(s', a'(k)), w_k ∝ 1 / u_k.

    q_next (n, E, B): one target evaluation per subset size k. u_k is the ensemble's
    standard deviation at a'(k); weights are normalised over k per transition.
    Returns (Y (B,), w (B, n)).
    """
    u = q_next.std(dim=1, unbiased=False)  # (n, B)
    inv = 1.0 / (u + eps)
    w = (inv / inv.sum(dim=0, keepdim=True)).transpose(0, 1)  # (B, n)
    q_min = q_next.min(dim=1).values.transpose(0, 1)  # (B, n)
    return reward + gamma * (1.0 - terminated) * (w * q_min).sum(dim=1), w


def critic_td_loss(
    q: torch.Tensor, target: torch.Tensor, members_rows: torch.Tensor | None = None
) -> torch.Tensor:
    """[PLCQL Alg. 1 l.11] sum_j mean_b (Q_j(s, a) - Y)^2. q (E, B), target (B,) -> scalar.
    ``members_rows`` (E, B) bool: each member's mean over its own rows only (the
    bootstrapped ensemble, ``critic_bootstrap``)."""
    err = (q - target.detach().unsqueeze(0)).pow(2)
    if members_rows is None:
        return err.mean(dim=1).sum()
    m = members_rows.to(err.dtype)
    return ((err * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)).sum()


def cf_logsumexp(
    q_cf: torch.Tensor,
    log_density: torch.Tensor | float,
    weights: torch.Tensor,
    temperature: float = 1.0,
) -> torch.Tensor:
    """[CFCQL eq. 6, continuous] sum_i lambda_i T logsumexp_m ((Q_j(s, a_i^m, a_-i) - log mu) / T).

    q_cf (E, n, B, M) (agent-major): Q with only agent i's action replaced by sample m;
    log_density: (n, B, M) or scalar, log density of the sampling distribution
    (importance correction); weights (n,) lambda_i, or (n, B) per row (the sampled
    estimator: m chosen agents per transition, lambda_i n / m). -> (E, B).
    """
    x = (q_cf - log_density) / temperature
    lse = temperature * torch.logsumexp(x, dim=-1)  # (E, n, B)
    return (lse * _rows(weights)).sum(dim=1)


def _rows(weights: torch.Tensor) -> torch.Tensor:
    """lambda as (n, 1) (one weight per agent) or (m, B) (one per sampled row)."""
    return weights[:, None] if weights.dim() == 1 else weights


class AgentRows(NamedTuple):
    """The sampled estimators' rows, grouped by agent: row (i, r) is agent i at transition
    ``idx[i, r]``; ``weight[i, r]`` is n / m on real rows (1 / P(i drawn for a
    transition)), 0 on padding."""

    idx: torch.Tensor  # (n, R) long
    weight: torch.Tensor  # (n, R) float


def agent_slots(n: int, m: int, B: int) -> int:
    """Rows per agent that ``agent_rows`` needs before padding: m ceil(B / n)."""
    return m * -(-B // n)


def agent_rows(
    n: int,
    m: int,
    B: int,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    slots: int | None = None,
) -> AgentRows:
    """m distinct agents per transition, each agent drawn for m B / n transitions of the
    batch (give or take m where n does not divide B), grouped by agent so that each
    agent's rows go through its own first-layer block in one batched matmul (no per-row
    weight gather).

    The draw: a random permutation ranks the transitions and a random permutation sigma
    labels the agents; rank r takes agents sigma((r + j) mod n) for j < m (distinct since
    m <= n). Every agent is drawn for a transition with probability exactly m / n, so
    ``(n / m) sum over drawn i of f_i`` is unbiased for ``sum_i f_i`` (as uniform m-subsets
    are); unlike independent draws, no agent goes a batch with far fewer rows than its
    share (stratified sampling). ``slots``: pad R to this many columns (>= m ceil(B/n));
    padding points at transition 0 with weight 0."""
    per = -(-B // n)  # ceil(B / n): ranks per residue class
    R = agent_slots(n, m, B) if slots is None else slots
    if agent_slots(n, m, B) > R:
        raise ValueError(f"slots={R} < m ceil(B/n) = {agent_slots(n, m, B)}")
    perm = torch.randperm(B, generator=generator, device=device)
    sigma = torch.randperm(n, generator=generator, device=device)
    ranks = torch.arange(n * per, device=device).view(per, n).transpose(0, 1)  # (n, per)
    pos = torch.arange(n, device=device)
    # slot j: position p holds the ranks r with (r + j) mod n = p
    r_pos = torch.cat([ranks[(pos - j).remainder(n)] for j in range(m)], dim=1)  # (n, m per)
    r_agent = r_pos[torch.argsort(sigma)]  # agent sigma(p) holds position p's ranks
    valid = r_agent < B
    idx = torch.where(valid, perm[r_agent.clamp_max(B - 1)], torch.zeros_like(r_agent))
    weight = valid.to(torch.float32) * (n / m)
    if idx.shape[1] < R:
        pad = R - idx.shape[1]
        idx = torch.cat([idx, idx.new_zeros(n, pad)], dim=1)
        weight = torch.cat([weight, weight.new_zeros(n, pad)], dim=1)
    return AgentRows(idx, weight)


def cf_expectation(q_cf: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """[PLCQL eq. 5, simplified form] sum_i lambda_i E_{a_i ~ pi_i} Q_j(s, a_i, a_-i).

    q_cf (E, n, B, M) with samples from the policy; weights (n,) or (n, B) -> (E, B).
    """
    return (q_cf.mean(dim=-1) * _rows(weights)).sum(dim=1)


def cf_logsumexp_discrete(
    q_all: torch.Tensor, legal: torch.Tensor, weights: torch.Tensor, temperature: float = 1.0
) -> torch.Tensor:
    """[CFCQL eq. 6, discrete] sum_i lambda_i logsumexp over agent i's legal actions.

    q_all (E, n, B, K): Q for every action of agent i, others from the dataset;
    legal (n, B, K) bool (rows with none legal count as all legal); weights (n,) or
    (n, B) -> (E, B).
    """
    legal = legal | ~legal.any(dim=-1, keepdim=True)
    x = (q_all / temperature).masked_fill(~legal, float("-inf"))
    return (temperature * torch.logsumexp(x, dim=-1) * _rows(weights)).sum(dim=1)


def weighted_mean(x: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """mean of x, or sum(w x) / sum(w) (the sampled rows: n / m each, so sum(w) = n B)."""
    return x.mean() if weights is None else (x * weights).sum() / weights.sum()


def actor_loss_continuous(
    q1_cf: torch.Tensor,
    pre_tanh: torch.Tensor,
    act_mask: torch.Tensor,
    reg: float = 1e-3,
    on: str = "tanh",
    row_weights: torch.Tensor | None = None,
    bc: float = 0.0,
    data_unit: torch.Tensor | None = None,
) -> torch.Tensor:
    """[PLCQL Alg. 1 l.22; CFCQL's regulariser] -mean_{i,b} Q_1(s, a_i = pi_i(o_i), a_-i)
    + reg * sum_i mean_{b,d} x_i^2, the mean over agent i's true action dims, where x is
    the tanh output (``on="tanh"``, CFCQL's) or its input (``"pre-tanh"``, which grows
    without bound as the actor saturates and so holds it off the action box's corners).

    ``bc > 0``: the behaviour-regularised actor (TD3+BC's form, alpha = 1 / bc; not the
    paper's): the Q term is divided by its own mean |Q_1| (no gradient through it), and
    ``bc * mean_{b,i,d} (tanh(pre)_i - data_unit_i)^2`` is added, the data's actions
    ``data_unit`` (B, n, A) on the actors' tanh scale [-1, 1] (``unit_actions``).

    q1_cf (n, B); pre_tanh (B, n, A) (padded dims are 0); act_mask (n, A) 1 on true dims.
    Sampled actor step: q1_cf (n, R) agent-grouped rows with ``row_weights`` (n, R).
    """
    B = pre_tanh.shape[0]
    t = torch.tanh(pre_tanh) if on == "tanh" or bc > 0.0 else None
    x = t if on == "tanh" else pre_tanh
    t2 = x.pow(2) * act_mask  # (B, n, A)
    per_agent = t2.sum(dim=(0, 2)) / (B * act_mask.sum(-1).clamp_min(1.0))  # (n,)
    q_term = weighted_mean(q1_cf, row_weights)
    if bc <= 0.0:
        return -q_term + reg * per_agent.sum()
    if data_unit is None:
        raise ValueError("actor_loss_continuous: bc > 0 needs the data's actions (data_unit)")
    scale = weighted_mean(q1_cf.abs(), row_weights).detach().clamp_min(1e-6)
    return -q_term / scale + bc * bc_loss_continuous(t, data_unit, act_mask) + reg * per_agent.sum()


def bc_loss_continuous(
    tanh_actions: torch.Tensor, data_unit: torch.Tensor, act_mask: torch.Tensor
) -> torch.Tensor:
    """Behaviour cloning: mean_{b,i,d} (tanh(pre)_i - data_unit_i)^2 over true action dims,
    both (B, n, A) on the actors' tanh scale [-1, 1]; act_mask (n, A)."""
    B = tanh_actions.shape[0]
    sq = (tanh_actions - data_unit).pow(2) * act_mask
    return sq.sum() / (B * act_mask.sum()).clamp_min(1.0)


def bc_loss_discrete(
    logp: torch.Tensor, data_actions: torch.Tensor, row_weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Behaviour cloning: the mean negative log-likelihood of the data's actions
    ``data_actions`` (the leading dims, int) under log-probabilities ``logp`` (..., K);
    a data action the mask calls illegal (-inf) is left out, not infinite."""
    nll = -logp.gather(-1, data_actions.unsqueeze(-1)).squeeze(-1)
    nll = nll.masked_fill(~torch.isfinite(nll), 0.0)
    return weighted_mean(nll, row_weights)


def unit_actions(
    actions: torch.Tensor, low: torch.Tensor, high: torch.Tensor, act_mask: torch.Tensor
) -> torch.Tensor:
    """Actions (B, n, A) in their bounds -> the actors' tanh scale: 2 (a - low) / (high -
    low) - 1 in [-1, 1] on true dims, 0 on padded ones."""
    width = (high - low).clamp_min(1e-12)
    return torch.where(act_mask > 0, 2.0 * (actions - low) / width - 1.0, torch.zeros_like(actions))


SATURATION_MARGIN = 0.01  # within 1% of the action range from a bound: |tanh| >= 0.98


def action_saturation(
    pre_tanh: torch.Tensor, act_mask: torch.Tensor, margin: float = SATURATION_MARGIN
) -> torch.Tensor:
    """Fraction of the agents' true action components within ``margin`` of the action
    range from a bound (a diagnostic, no gradient): the action is
    low + (tanh(x) + 1) / 2 (high - low), so that is |tanh(x)| >= 1 - 2 margin, where
    tanh's gradient has all but vanished. pre_tanh (..., n, A); act_mask (n, A)."""
    with torch.no_grad():
        at = (torch.tanh(pre_tanh).abs() >= 1.0 - 2.0 * margin).to(pre_tanh.dtype)
        m = act_mask.to(pre_tanh.dtype).expand_as(at)
        return (at * m).sum() / m.sum().clamp_min(1.0)


def actor_loss_discrete(
    logits: torch.Tensor,
    q1_all: torch.Tensor,
    entropy_coef: float = 0.0,
    row_weights: torch.Tensor | None = None,
    bc: float = 0.0,
    data_actions: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact expectation over legal actions: -mean_{b,i} sum_a pi_i(a|o_i) Q_1(s, a, a_-i) - beta H.

    logits, q1_all: same shape, (..., K); logits masked (-inf illegal); ``row_weights``
    (the leading dims) weight the mean (sampled rows). ``bc > 0``: the behaviour-
    regularised actor (as ``actor_loss_continuous``): the Q term divided by its mean
    |value| and ``bc`` x the data's actions' negative log-likelihood added,
    ``data_actions`` (the leading dims, int). -> (loss, entropy).
    """
    logp = torch.log_softmax(logits, dim=-1)
    p = logp.exp()
    finite = torch.isfinite(logits)
    ev = (p * q1_all.masked_fill(~finite, 0.0)).sum(dim=-1)
    ent = -(p * logp.masked_fill(~finite, 0.0)).sum(dim=-1)
    ent_mean = weighted_mean(ent, row_weights)
    q_term = weighted_mean(ev, row_weights)
    if bc <= 0.0:
        return -q_term - entropy_coef * ent_mean, ent_mean
    if data_actions is None:
        raise ValueError("actor_loss_discrete: bc > 0 needs the data's actions")
    scale = weighted_mean(ev.abs(), row_weights).detach().clamp_min(1e-6)
    clone = bc_loss_discrete(logp, data_actions, row_weights)
    return -q_term / scale + bc * clone - entropy_coef * ent_mean, ent_mean


def uncertainty_weight(u: torch.Tensor, temperature: float) -> torch.Tensor:
    """[PLCQL Alg. 1 l.13] w = sigmoid(-u_Q T) + 0.5 (in (0.5, 1.5); 1 at u = 0)."""
    return torch.sigmoid(-u * temperature) + 0.5


def bandit_reward(
    q1_next: torch.Tensor,
    u: torch.Tensor,
    temperature: float,
    weighted: bool = True,
    form: str = "paper",
    q_mean: torch.Tensor | None = None,
    beta: float = 0.0,
    novelty: torch.Tensor | None = None,
    price: float = 0.0,
) -> torch.Tensor:
    """[PLCQL Alg. 1 l.14] the PAR policy's reward; ``weighted=False`` is the w = 1 ablation.

    ``paper``: r = w Q_1(s', a'(k)). With w in (0.5, 1.5) this shrinks |Q_1| under
    uncertainty, which *raises* the reward when Q_1 < 0. ``sign-aware``:
    r = Q_1 - |Q_1| (1 - w): equal to the paper's for Q_1 >= 0, and uncertainty lowers
    the reward for Q_1 < 0 too (docs/algorithm.md, "Options outside the paper").
    ``lower-confidence``: r = mean_E Q(s', a'(k)) - beta u, the ensemble's lower
    confidence bound on the target's value (``q_mean``: the ensemble mean; u its standard
    deviation; no w, no temperature; docs/par-testbed.md).
    ``coverage-priced``: r = mean_E Q(s', a'(k)) - price nu(s', a'(k)), ``novelty`` nu the
    joint action's distillation error relative to the data batch's (``CoverageModel``):
    the target's value less a price for leaving the data (docs/par-testbed.md).
    """
    if form == "coverage-priced":
        if q_mean is None or novelty is None:
            raise ValueError(
                "bandit_reward coverage-priced: needs the ensemble mean and the novelty"
            )
        return (q_mean - price * novelty).detach()
    if form == "lower-confidence":
        if q_mean is None:
            raise ValueError("bandit_reward lower-confidence: needs the ensemble mean")
        return (q_mean - beta * u).detach()
    if not weighted:
        return q1_next.detach()
    w = uncertainty_weight(u, temperature)
    if form == "paper":
        r = q1_next * w
    elif form == "sign-aware":
        r = q1_next - q1_next.abs() * (1.0 - w)
    else:
        raise ValueError(
            "bandit_reward: expected 'paper', 'sign-aware', 'lower-confidence' "
            f"or 'coverage-priced', got {form!r}"
        )
    return r.detach()


def relative_novelty(
    err_next: torch.Tensor, err_data: torch.Tensor, eps: float = 1e-8
) -> torch.Tensor:
    """nu = err(s', a'(k)) / mean_b err(s_b, a_b): a target's distillation error in units
    of the data batch's (about 1 inside the data, growing away from it)."""
    return err_next / err_data.mean().clamp_min(eps)


def normalise_advantage(
    adv: torch.Tensor, mask: torch.Tensor | None = None, eps: float = 1e-8
) -> torch.Tensor:
    """(A - mean) / std over the rows in ``mask`` (all rows if None)."""
    if mask is None:
        return (adv - adv.mean()) / (adv.std(unbiased=False) + eps)
    m = mask.float()
    cnt = m.sum().clamp_min(1.0)
    mean = (adv * m).sum() / cnt
    var = ((adv - mean).pow(2) * m).sum() / cnt
    return (adv - mean) / (var.sqrt() + eps)


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return x.mean()
    m = mask.float()
    return (x * m).sum() / m.sum().clamp_min(1.0)


def ppo_clip_loss(
    logp_new: torch.Tensor,
    logp_old: torch.Tensor,
    adv: torch.Tensor,
    clip: float,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """[PLCQL Alg. 1 l.27] -E[min(rho A, clip(rho, 1-eps, 1+eps) A)], rho = pi/pi_old.

    Returns (loss, fraction of rows where the clip was active).
    """
    ratio = torch.exp(logp_new - logp_old.detach())
    adv = adv.detach()
    surr = torch.minimum(ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv)
    clipped = ((ratio - 1.0).abs() > clip).float()
    return -masked_mean(surr, mask), masked_mean(clipped, mask)


def value_loss(
    v: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """[PLCQL Alg. 1 l.15] mean (V_par(s') - r_par)^2."""
    return masked_mean((v - target.detach()).pow(2), mask)


def categorical_entropy(logits: torch.Tensor) -> torch.Tensor:
    logp = F.log_softmax(logits, dim=-1)
    return -(logp.exp() * logp).sum(dim=-1)
