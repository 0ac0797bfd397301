"""The methods compared, as objects: each says how it builds the TD target (step 1 of
Algorithm 1) and what it trains, so the update never compares a variant's name.

A method draws the number of agents k whose next actions are replaced (``draw_k``) and
builds the target from it (``target``); SPaCQL overrides ``target`` with its weighted
sum over every k. ``critic_loss`` (step 2) and ``actor_loss`` (step 4) are the critic's
and the actors' losses: the counterfactual penalty and Algorithm 1's actor here, a
baseline's own in ``core.baselines``. Flags say which of the update's other parts a
method has: the PAR policy, the uncertainty weight in the bandit reward, the
counterfactual penalty, a critic at all; ``settings`` are the fields it sets itself
(ma-td3bc's published TD3+BC settings). A new method is a subclass (here or in
``core.baselines``) and a row of ``core.methods.METHODS``.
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
    actor_objective: Any  # core.steps.ActorObjective
    box: Any  # core.penalty.Bounds of continuous actions (None: discrete)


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
class CriticGrad:
    """The critic loss's parts, its gradient already in the critic's ``.grad``."""

    q: torch.Tensor  # (E, B) Q_j(s, a), detached
    td: torch.Tensor  # sum_j mean_b (Q_j - Y)^2
    penalty: torch.Tensor  # the conservative term, its weight included (xi_c for CFCQL)
    # a critic of the method's own, already stepped (MAICQ): its gradient norm; the Q
    # ensemble's optimiser then does not step
    grad_norm: torch.Tensor | None = None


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
    action_kinds: tuple[str, ...] = ("continuous", "discrete")  # the tasks it is defined for
    # the speed package implements its critic loss (the counterfactual penalty); a method
    # with a loss of its own runs the plain path (core/algorithm.py)
    fast_path: bool = True
    # (field, value) pairs it sets itself where the configuration leaves the field at its
    # declared default (``CoreConfig``); a value given explicitly wins
    settings: tuple[tuple[str, Any], ...] = ()

    def problems(self, cfg: Any) -> list[str]:
        """What in ``cfg`` (a CoreConfig) this method cannot run with, one message each."""
        return []

    def own_networks(self, spec: AgentSpec, cfg: Any) -> torch.nn.Module | None:
        """Networks of the method's own beside the learner's (``nets.method_nets``), or
        None. Their ``online`` part gets an optimiser (group ``method``, at ``critic_lr``)
        and ``set_input_stats(stats)`` the dataset's statistics; they travel with the
        learner's state (checkpoints, the RLModule)."""
        return None

    def critic_loss(self, up: Learner, b: Batch, a: torch.Tensor, y: torch.Tensor) -> CriticGrad:
        """Step 2: TD + alpha x the counterfactual penalty (the path's ``critic_backward``),
        its gradient left in the critic's ``.grad``."""
        return up.path.critic_backward(b, a, y)

    def actor_loss(
        self, up: Learner, b: Batch, a: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Step 4: Algorithm 1's actor loss (TD3+BC's with ``actor_bc``) and the share of
        action components at a bound (NaN on discrete tasks)."""
        return up.actor_objective.loss(b, a)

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
        cfg = up.cfg
        if cfg.par_warmup_k and up.num_updates < cfg.par_warmup_updates:
            k = torch.full_like(k, cfg.par_warmup_k)  # the warm-up's fixed k (drawn above
            # all the same, so the RNG stream does not depend on the option)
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


def bootstrap_rows(up: Learner, q: torch.Tensor) -> torch.Tensor | None:
    """``critic_bootstrap`` > 0: the (E, B) rows each member trains on; else None."""
    p = up.cfg.critic_bootstrap
    if p <= 0:
        return None
    return torch.rand(q.shape, generator=up.gen, device=q.device) < p
