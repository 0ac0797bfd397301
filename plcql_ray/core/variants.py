"""The methods compared, as objects: each says how it builds the TD target (step 1 of
Algorithm 1) and what it trains, so the update never compares a variant's name.

A method draws the number of agents k whose next actions are replaced (``draw_k``) and
builds the target from it (``target``); SPaCQL overrides ``target`` with its weighted
sum over every k. Flags say which of the update's other parts a method has: the PAR
policy, the uncertainty weight in the bandit reward, the counterfactual penalty, a critic
at all. A new baseline is a subclass here and a row of ``METHODS``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import torch

from plcql_ray.core import losses
from plcql_ray.core import par as par_math
from plcql_ray.core.batch import Batch, encode_actions
from plcql_ray.core.spec import AgentSpec


class Learner(Protocol):
    """What a method's target reads of the learner (``core.update.PLCQLUpdater``)."""

    cfg: Any  # CoreConfig (which imports this module)
    spec: AgentSpec
    nets: Any  # PLCQLNetworks
    device: torch.device
    gen: torch.Generator
    reward_scale: float
    low: torch.Tensor
    high: torch.Tensor
    act_mask: torch.Tensor
    path: Any  # the update's costly functions: core.algorithm.PlainPath or speed.FastPath


class ParTarget(NamedTuple):
    """Step 1's output: the subset drawn, the next joint action and the TD target."""

    k: torch.Tensor  # (B,) subset size drawn (or fixed), n where no a' was logged
    logp_old: torch.Tensor | None  # (B,) log pi_par(k | s') at sampling time
    mask: torch.Tensor  # (B, n) agents replaced
    a_next: torch.Tensor  # (B, n, A) a'(k), encoded for the critic
    y: torch.Tensor  # (B,) TD target
    target_evals: int  # target-ensemble evaluations per transition
    spacql_w: torch.Tensor | None = None  # (B, n) SPaCQL's weights w_k
    spacql_u: torch.Tensor | None = None  # (n, B) SPaCQL's target uncertainty u_k
    order: torch.Tensor | None = None  # (B, n) par_agents scored: the subset's draw order


class KDraw(NamedTuple):
    """How many agents to replace per transition, and how the choice was made."""

    k: torch.Tensor  # (B,) in 1..n
    logp: torch.Tensor | None = None  # log pi_par(k | s') (None: not drawn from pi_par)
    scores: torch.Tensor | None = None  # (B, n) agent scores (par_agents: scored)


@dataclass(frozen=True)
class Variant:
    """A method of the comparison: what it trains and how its target is built."""

    default_ensemble: int = 10  # E when ensemble_size is None
    min_ensemble: int = 1  # smallest E it is defined for (an uncertainty needs 2)
    par_policy: bool = False  # trains the PAR policy (the contextual bandit over k)
    uncertainty_weight: bool = True  # the bandit reward carries w (False: w = 1)
    penalty: bool = True  # the counterfactual conservative penalty (False: alpha unused)
    critic: bool = True  # trains a critic (False: behaviour cloning, the actors alone)
    actor_bc: float = 0.0  # the actor's behaviour-cloning weight when actor_bc is None
    uses_k: bool = False  # reads the config's k (fixed-k)

    def draw_k(self, up: Learner, b: Batch) -> KDraw:
        """k = n: every agent's next action from the target actors."""
        return KDraw(torch.full((b.size,), up.spec.n_agents, device=up.device, dtype=torch.int64))

    @torch.no_grad()
    def target(self, up: Learner, b: Batch) -> ParTarget:
        """[PLCQL Alg. 1 l.6-10] k per transition, a uniformly random (or scored) k-subset
        of agents replaced by the target actors, the rest logged; Y on a'(k)."""
        n = up.spec.n_agents
        draw = self.draw_k(up, b)
        k = torch.where(b.has_next, draw.k, torch.full_like(draw.k, n))  # no a' -> k = n
        logp, order = draw.logp, None
        if draw.scores is not None:  # par_agents scored: which k agents, from the scores
            subset, order = par_math.scored_subset(k, draw.scores, up.gen)
            logp = logp + par_math.plackett_luce_logp(draw.scores, order, k)
        pi_next = next_policy_actions(up, b)
        logged_next = encode_actions(b.next_actions, up.spec)
        if order is None:
            subset = par_math.subset_mask(k, n, up.gen)
        mask = par_math.force_full_replacement(subset, b.has_next)
        a_next = par_math.replace_actions(logged_next, pi_next, mask)  # (B, n, A)
        q_t = up.nets.critic_target(b.next_state, a_next)  # (E, B)
        y = losses.td_target(b.reward * up.reward_scale, b.terminated, q_t, up.cfg.gamma)
        return ParTarget(k, logp, mask, a_next, y, 1, order=order)


@dataclass(frozen=True)
class ParPolicyK(Variant):
    """PLCQL: k ~ pi_par(. | s'), the learned contextual bandit."""

    par_policy: bool = True

    def draw_k(self, up: Learner, b: Batch) -> KDraw:
        logits, scores = up.nets.par.logits_and_scores(b.next_state)  # (B, n) each
        k = par_math.sample_categorical(logits, up.gen) + 1  # (B,) in 1..n
        logp = torch.log_softmax(logits, -1).gather(1, (k - 1)[:, None])[:, 0]
        return KDraw(k, logp, scores)


@dataclass(frozen=True)
class FixedK(Variant):
    """k = the config's k for every transition."""

    uses_k: bool = True

    def draw_k(self, up: Learner, b: Batch) -> KDraw:
        return KDraw(torch.full((b.size,), up.cfg.k, device=up.device, dtype=torch.int64))


@dataclass(frozen=True)
class EveryK(Variant):
    """SPaCQL: one random subset per k = 1..n, their targets weighted by inverse
    uncertainty (``losses.spacql_target``)."""

    @torch.no_grad()
    def target(self, up: Learner, b: Batch) -> ParTarget:
        n, B = up.spec.n_agents, b.size
        k = torch.full((B,), n, device=up.device, dtype=torch.int64)
        pi_next = next_policy_actions(up, b)
        logged_next = encode_actions(b.next_actions, up.spec)
        masks = par_math.force_full_replacement(
            par_math.spacql_masks(B, n, up.gen, up.device), b.has_next
        )
        a_next_all = par_math.replace_actions(logged_next, pi_next, masks)  # (n, B, n, A)
        q_t = up.path.every_k_target_q(b.next_state, a_next_all)  # (n, E, B)
        y, w_k = losses.spacql_target(b.reward * up.reward_scale, b.terminated, q_t, up.cfg.gamma)
        u_k = q_t.std(dim=1, unbiased=False)  # (n, B)
        # the bandit-reward/log path uses the k = n configuration
        return ParTarget(k, None, masks[-1], a_next_all[-1], y, n, w_k, u_k)


@torch.no_grad()
def next_policy_actions(up: Learner, b: Batch) -> torch.Tensor:
    """The target actors' next actions, encoded for the critic (B, n, A): sampled from the
    categorical actors, or the deterministic actors' with target-policy smoothing."""
    spec, nets, cfg = up.spec, up.nets, up.cfg
    if spec.discrete:
        logits = nets.actor_target(b.next_obs, b.next_legal)
        return encode_actions(par_math.sample_categorical(logits, up.gen), spec)
    act, _ = nets.actor_target(b.next_obs)
    return par_math.smoothed_target_actions(
        act, up.low, up.high, up.act_mask, cfg.target_noise, cfg.target_noise_clip, up.gen
    )


METHODS: dict[str, Variant] = {
    "plcql": ParPolicyK(min_ensemble=2),
    "plcql-w1": ParPolicyK(uncertainty_weight=False),
    "fixed-k": FixedK(),
    "k-n": Variant(),
    "spacql": EveryK(min_ensemble=2),
    "cfcql": Variant(default_ensemble=2),  # CFCQL's twin Q
    # reference learners (Table 2's MA-TD3+BC; behaviour cloning): what the data allows
    # MA-TD3+BC: twin Q, every agent's next action from the target actors, no penalty,
    # TD3+BC's actor with its alpha 2.5 (actor_bc = 1 / alpha); actor_bc 0 is MA-TD3
    "ma-td3bc": Variant(default_ensemble=2, penalty=False, actor_bc=0.4),
    "bc": Variant(default_ensemble=1, penalty=False, critic=False),
}
VARIANTS = tuple(METHODS)
