"""Our ``awac`` and ``iql`` against CFCQL's discrete AWAC and IQL learners (thu-rllab/CFCQL,
``discrete/src/learners/awac_learner.py`` and ``iql_learner.py``, the baselines of the
CFCQL and PLCQL papers' SMAC tables): the same critic, value and actors, the same
transitions, the same gradients (docs/algorithm.md, "Baselines").

Their learners are imported from a checkout given on the command line and run unchanged
on one-step episodes (each transition an episode of two steps: s with a, s' with the
data's a'). They train per-agent Q networks ``Q_i(s, o_i, .)``; in their place a stand-in
with their networks' interface returns our centralised twin critic with agent i's action
varied and the others' the data's, ``Q(s, c, a_-i)`` (and our V(s) for IQL's value
network), so their losses differentiate into our networks; their controller returns our
actors' probabilities. Their optimisers' ``step`` records the gradients instead, their
gradient clipping is out of reach; ours are read after our losses' backward passes. AWAC
runs with 3 agents (its per-agent targets are the centralised target's parts); IQL with
1, where a per-agent value V_i(s, o_i) and our V(s) are the same function (with several
agents theirs has one advantage per agent, ours one shared by all). Their critic loss
averages the twin's losses and ours (Algorithm 1's) sums them: our critic gradient is
compared at half its size. Shapes: state 12, observations 8, 5 actions (one illegal per
agent in a third of the rows), batch 64. Get their code with the search tool's fetch
(github:thu-rllab/CFCQL), then `git --git-dir=<mirror> archive HEAD discrete/src | tar
-x -C "$SCRATCH"`; it is only imported, never copied into the project.

    python experiments/diagnostics/scripts/awac_iql_against_cfcql.py CFCQL_DISCRETE_SRC \\
        [--seeds 3]

Prints, per seed and method, the critic's (and IQL's value's) and the actors' largest
relative gradient difference; exits 1 if any is above 1e-4.
"""

from __future__ import annotations

import sys

import torch
from cfcql_discrete import (  # this directory's helpers
    NO_LOGGER,
    OurActors,
    batch_with_illegal_actions,
    episodes,
    grads,
    record_instead_of_step,
    relative,
    scheme,
    their_args,
    their_learner,
)
from seeded_check import seeded_check  # this directory's helper
from torch import nn

from plcql_ray.core import baselines, losses
from plcql_ray.core.batch import Batch, encode_actions
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

S, O, K, B = 12, 8, 5, 64


class CounterfactualQ(nn.Module):
    """Their ``DoubleQNetwork``'s interface on our twin critic: for step 0 (s, a) and 1
    (s', a'), member j's Q with agent i's action set to each c -> (bs, 2, n, K) per head."""

    def __init__(self, critic, b: Batch, spec: AgentSpec):
        super().__init__()
        self.critic, self.b, self.spec = critic, b, spec

    def _build_inputs(self, batch, bs, max_t):
        return None  # the stand-in reads its batch directly

    def both(self, _x):
        b, spec = self.b, self.spec
        now = self.critic.counterfactual_onehot(b.state, encode_actions(b.actions, spec))
        nxt = self.critic.counterfactual_onehot(b.next_state, encode_actions(b.next_actions, spec))
        q = torch.stack([now, nxt], dim=2)  # (E, n, 2, B, K)
        q = q.permute(0, 3, 2, 1, 4)  # (E, B, 2, n, K)
        return q[0], q[1]

    def forward(self, x):
        return torch.min(*self.both(x))


class OurValue(nn.Module):
    """Their ``ValueNetwork``'s interface on our V(s) (IQL's): (bs, 2, n, 1)."""

    def __init__(self, par, b: Batch, n: int):
        super().__init__()
        self.par, self.b, self.n = par, b, n

    def _build_inputs(self, batch, bs, max_t):
        return None

    def forward(self, _x):
        v = torch.stack([self.par.v(self.b.state), self.par.v(self.b.next_state)], dim=1)
        return v[:, :, None, None].expand(-1, -1, self.n, 1)


def updater(variant: str, n: int, seed: int) -> tuple[PLCQLUpdater, Batch]:
    spec = AgentSpec.discrete_agents(n, S, O, K)
    cfg = CoreConfig(variant=variant, reward_scale=1.0, critic_hidden=(64, 64), actor_hidden=(64,))
    up = PLCQLUpdater(cfg, spec, seed=seed)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # a target unlike the online critic, as after some training
        for p in up.nets.critic_target.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return up, batch_with_illegal_actions(spec, B, seed)


def our_critic_grad(up: PLCQLUpdater, b: Batch, a: torch.Tensor) -> list[torch.Tensor]:
    """Our critic's TD gradient on the method's own target, at half its size (their critic
    loss averages the twin's losses, ours sums them)."""
    y = up.cfg.method.target(up, b).y
    up.nets.critic.zero_grad()
    losses.critic_td_loss(up.nets.critic(b.state, a), y, None).backward()
    return [0.5 * g for g in grads(up.nets.critic.parameters())]


def our_actor_grad(up: PLCQLUpdater, b: Batch, a: torch.Tensor) -> list[torch.Tensor]:
    up.nets.actor.zero_grad()
    up.cfg.method.actor_loss(up, b, a)[0].backward()
    return grads(up.nets.actor.parameters())


def awac(src: str, seed: int) -> tuple[float, float]:
    up, b = updater("awac", 3, seed)
    cfg, nets, spec = up.cfg, up.nets, up.spec
    a = encode_actions(b.actions, spec)
    our_critic, our_actor = our_critic_grad(up, b, a), our_actor_grad(up, b, a)

    mod = their_learner(src, "awac_learner")
    args = their_args(3, K, S, lr=1e-3, beta=cfg.awr_beta, gamma=cfg.gamma, alpha=cfg.tau)
    mod.DoubleQNetwork = lambda scheme, args: CounterfactualQ(nets.critic, b, spec)
    learner = mod.AWACLearner(OurActors(nets.actor, b), scheme(S, O, K), NO_LOGGER, args)
    learner.target_q = CounterfactualQ(nets.critic_target, b, spec)
    got: dict[str, list[torch.Tensor]] = {}
    record_instead_of_step(learner.q_optimiser, learner.q_params, got, "q")
    record_instead_of_step(learner.agent_optimiser, learner.agent_params, got, "agent")
    nets.actor.zero_grad()
    learner.train(episodes(b), t_env=0, log=None)
    return relative(our_critic, got["q"]), relative(our_actor, got["agent"])


def iql(src: str, seed: int) -> tuple[float, float, float]:
    up, b = updater("iql", 1, seed)
    cfg, nets, spec = up.cfg, up.nets, up.spec
    a = encode_actions(b.actions, spec)
    our_critic = our_critic_grad(up, b, a)
    with torch.no_grad():
        q_t = nets.critic_target(b.state, a).min(0).values
    nets.par.zero_grad()
    baselines.expectile_loss(q_t - nets.par.v(b.state), cfg.iql_expectile).backward()
    our_value = grads(nets.par.parameters())
    our_actor = our_actor_grad(up, b, a)

    mod = their_learner(src, "iql_learner")
    args = their_args(
        1, K, S, lr=1e-3, tau=cfg.iql_expectile, beta=cfg.awr_beta, gamma=cfg.gamma, alpha=cfg.tau
    )
    mod.DoubleQNetwork = lambda scheme, args: CounterfactualQ(nets.critic, b, spec)
    mod.ValueNetwork = lambda scheme, args: OurValue(nets.par, b, 1)
    learner = mod.IQLLearner(OurActors(nets.actor, b), scheme(S, O, K), NO_LOGGER, args)
    learner.target_q = CounterfactualQ(nets.critic_target, b, spec)
    got: dict[str, list[torch.Tensor]] = {}
    record_instead_of_step(learner.q_optimiser, learner.q_params, got, "q")
    record_instead_of_step(learner.value_optimiser, learner.value_params, got, "v")
    record_instead_of_step(learner.agent_optimiser, learner.agent_params, got, "agent")
    nets.actor.zero_grad()
    learner.train(episodes(b), t_env=0, log=None)
    return (
        relative(our_critic, got["q"]),
        relative(our_value, got["v"]),
        relative(our_actor, got["agent"]),
    )


def one_seed(src: str, seed: int) -> float:
    dq, da = awac(src, seed)
    iq, iv, ia = iql(src, seed)
    print(
        f"seed {seed}: awac critic {dq:.2e}, actors {da:.2e}; "
        f"iql critic {iq:.2e}, value {iv:.2e}, actors {ia:.2e}"
    )
    return max(dq, da, iq, iv, ia)


if __name__ == "__main__":
    sys.exit(seeded_check(__doc__, "CFCQL's discrete/src directory", one_seed))
