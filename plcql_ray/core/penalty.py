"""CFCQL's counterfactual conservative penalty xi_c as plain math (docs/algorithm.md,
"The critic step"): the sampled counterfactual actions, and the penalty's counterfactual
half evaluated on every counterfactual joint action materialised.

For each agent i only a_i changes, the others keep their dataset actions:

    xi_c = alpha sum_j mean_b sum_i lambda_i (LSE_i,j(s) - Q_j(s, a))

``counterfactual_term`` is sum_j mean_b sum_i lambda_i LSE_i,j; the critic loss subtracts
the dataset-action half. ``core.speed.penalty`` computes the same term in cache-sized
chunks on a state block shared with the TD step.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch

from plcql_ray.core import losses
from plcql_ray.core.batch import Batch
from plcql_ray.core.spec import AgentSpec

# The configuration and the networks are typed Any here (``CoreConfig``, ``PLCQLNetworks``,
# ``QEnsemble``): both modules import the methods, which import this one.


class Bounds(NamedTuple):
    """The continuous action box: (n, A) lower and upper bounds and the valid-component
    mask (agents with fewer action components are padded)."""

    low: torch.Tensor
    high: torch.Tensor
    mask: torch.Tensor


def candidates(
    cfg: Any,
    spec: AgentSpec,
    nets: Any,
    b: Batch,
    gen: torch.Generator,
    box: Bounds,
    idx: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor | float]:
    """Continuous penalty samples (n, X, M', A), agent-major, and their log densities
    (n, X, M'): M uniform in the box (``cql_sampling: uniform``), plus M around pi_i(o_i)
    and M around pi_i(o'_i) with Gaussian noise (``uniform+policy``); ``penalty_form:
    expectation``: M around pi_i(o_i), no density.

    X = B: every agent at every transition (the exact term). ``idx`` (n, R): agent i's
    candidates only at transitions ``idx[i]`` (the sampled term's rows), so X = R and no
    random numbers are drawn for counterfactuals the estimator does not use."""
    n, A = spec.n_agents, spec.act_dim
    X = b.size if idx is None else idx.shape[1]
    M, device = cfg.cql_samples, b.state.device
    low, high, mask = box
    lo, hi, m = low[:, None, None], high[:, None, None], mask[:, None, None]  # (n,1,1,A)
    agents = torch.arange(n, device=device)[:, None]

    def policy(o: torch.Tensor) -> torch.Tensor:  # (n, X, 1, A)
        pi = nets.actor(o)[0].transpose(0, 1)  # (n, B, A)
        return (pi if idx is None else pi[agents, idx])[:, :, None]

    with torch.no_grad():
        if cfg.penalty_form == "expectation":
            noise = torch.randn((n, X, M, A), generator=gen, device=device)
            cand = policy(b.obs) + cfg.cql_policy_noise * noise * m
            return torch.maximum(torch.minimum(cand, hi), lo) * m, 0.0
        u = torch.rand((n, X, M, A), generator=gen, device=device)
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
            eps = torch.randn((n, X, M, A), generator=gen, device=device) * sig * m
            parts.append(torch.maximum(torch.minimum(pi + eps, hi), lo) * m)
            logds.append(
                -0.5 * (eps / sig).pow(2).sum(-1) - d * (np.log(sig) + 0.5 * np.log(2 * np.pi))
            )
        return torch.cat(parts, dim=2), torch.cat(logds, dim=2)


def counterfactual_q(
    critic: Any, s: torch.Tensor, a: torch.Tensor, agent: torch.Tensor, cand: torch.Tensor
) -> torch.Tensor:
    """Q_j of every counterfactual joint action, materialised: row r is the transition
    (s[r], a[r]) with agent ``agent[r]``'s action replaced by each of ``cand[r]``.
    s (N, S), a (N, n, A), agent (N,), cand (N, X, A) -> (E, N, X). One critic call over
    all N X joint actions (batch statistics, where the critic uses them, are theirs)."""
    N, X, A = cand.shape
    n = a.shape[1]
    joint = a[:, None].expand(N, X, n, A).clone()  # (N, X, n, A)
    joint[
        torch.arange(N, device=a.device)[:, None], torch.arange(X, device=a.device), agent[:, None]
    ] = cand  # the row's agent <- its candidates
    q = critic(s[:, None].expand(N, X, s.shape[-1]).reshape(N * X, -1), joint.reshape(N * X, n, A))
    return q.reshape(q.shape[0], N, X)


def counterfactual_term(
    cfg: Any,
    spec: AgentSpec,
    nets: Any,
    b: Batch,
    a_enc: torch.Tensor,
    gen: torch.Generator,
    cf_weights: torch.Tensor,
    box: Bounds | None,
) -> torch.Tensor:
    """sum_j mean_b sum_i lambda_i LSE_i,j (a scalar with the critic's gradient): exact over
    every agent, or over m agents drawn per transition (``penalty_agents``, weights
    lambda_i n / m). Continuous: M' sampled a_i with the importance correction (or their
    mean, ``penalty_form: expectation``); discrete: the exact logsumexp over a_i's legal
    actions. Rows are (agent i, transition t) pairs."""
    n, B, device = spec.n_agents, b.size, a_enc.device
    m = cfg.sampled_agents("penalty_agents", n)
    agents = torch.arange(n, device=device)[:, None]
    if m is None:  # every agent at every transition
        idx = torch.arange(B, device=device).expand(n, B)
        weight = cf_weights[:, None].expand(n, B)
    else:
        rows = losses.agent_rows(n, m, B, gen, device)
        idx, weight = rows.idx, cf_weights[:, None] * rows.weight
    if spec.discrete:  # every action of the row's agent
        K = spec.n_actions_max
        cand = torch.eye(K, device=device).expand(n, idx.shape[1], K, K)
        logd: torch.Tensor | float = 0.0
    else:
        cand, logd = candidates(cfg, spec, nets, b, gen, box, None if m is None else idx)
    real = weight > 0  # (n, R): drops the sampled layout's empty rows
    trans, agent = idx[real], agents.expand_as(idx)[real]
    q = counterfactual_q(nets.critic, b.state[trans], a_enc[trans], agent, cand[real])
    q, w = q.float()[:, None], weight[real][None]  # (E, 1, N, X), (1, N)
    if spec.discrete:
        term = losses.cf_logsumexp_discrete(q, b.legal[trans, agent][None], w, cfg.lse_temperature)
    elif cfg.penalty_form == "expectation":
        term = losses.cf_expectation(q, w)
    else:
        logd = logd if isinstance(logd, float) else logd[real][None]
        term = losses.cf_logsumexp(q, logd, w, cfg.lse_temperature)
    return term.sum() / B
