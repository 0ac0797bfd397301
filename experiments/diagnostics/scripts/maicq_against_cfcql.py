"""Our ``maicq`` against the ICQ learner in CFCQL's discrete code (thu-rllab/CFCQL,
``discrete/src/learners/icq_learner.py``, the MAICQ baseline of the CFCQL and PLCQL
papers): the same weights and the same transitions give the same gradients of the critic
(utilities and mixer) and of the actors (docs/algorithm.md, "Baselines").

Their ``ICQLearner`` is imported from a checkout given on the command line and run
unchanged, on one-step episodes (each transition an episode of two steps: s with a, and
s' with the data's a'), where their TD(lambda) return is the one-step target ours is.
Their critic (``OffPGCritic``) and mixer (``QMixer``) take our ``FactorisedCritic``'s
weights; their controller is a stand-in that returns our actors' action probabilities, so
their actor loss differentiates into our actors. Their optimisers' ``step`` is replaced
by one that records the gradients and leaves the weights as they are, and their gradient
clipping is set out of reach; ours are read after our losses' backward passes, without a
step. Shapes: 3 agents, state 12, observations 8, 5 actions (one illegal per agent in a
third of the rows), batch 64, hidden 256 and mixer 32 (ICQ's), gamma 0.99. Get their code
with the search tool's fetch (github:thu-rllab/CFCQL), then
`git --git-dir=<mirror> archive HEAD discrete/src | tar -x -C "$SCRATCH"`; it is only
imported, never copied into the project.

    python experiments/diagnostics/scripts/maicq_against_cfcql.py CFCQL_DISCRETE_SRC \\
        [--seeds 3]

Prints, per seed, the critic's and the actors' largest relative gradient difference;
exits 1 if any is above 1e-4.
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

from plcql_ray.core.batch import encode_actions
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

N, S, O, K, B = 3, 12, 8, 5, 64


def copy_weights(ours, critic, mixer) -> None:
    """Our utilities and mixer (``FactorisedCritic.online``) into their modules."""
    u, m = ours["utilities"], ours["mixer"]
    pairs = [
        (critic.fc1, u.body.net[0]),
        (critic.fc2, u.body.net[2]),
        (critic.fc_v, u.value),
        (critic.fc3, u.advantage),
        (mixer.hyper_w_1, m.hyper_w1),
        (mixer.hyper_w_final, m.hyper_w2),
        (mixer.hyper_b_1, m.hyper_b1),
        (mixer.V[0], m.value.net[0]),
        (mixer.V[2], m.value.net[2]),
    ]
    with torch.no_grad():
        for theirs, mine in pairs:
            theirs.weight.copy_(mine.weight)
            theirs.bias.copy_(mine.bias)


def one_seed(src: str, seed: int) -> float:
    spec = AgentSpec.discrete_agents(N, S, O, K)
    cfg = CoreConfig(variant="maicq", reward_scale=1.0, actor_hidden=(64,))
    up = PLCQLUpdater(cfg, spec, seed=seed)
    b = batch_with_illegal_actions(spec, B, seed)
    mc = up.nets.method_nets
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # a target unlike the online networks, as after some training
        for p in mc.target.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))

    # ours: the critic's and the actors' gradients from the same weights
    t = cfg.method.target(up, b)
    mc.online.zero_grad()
    ((mc.q_tot(b.state, b.obs, b.actions) - t.y).pow(2).mean()).backward()
    our_critic = grads(mc.online.parameters())
    up.nets.actor.zero_grad()
    loss, _ = cfg.method.actor_loss(up, b, encode_actions(b.actions, spec))
    loss.backward()
    our_actor = grads(up.nets.actor.parameters())

    # theirs, unchanged, on the same weights
    mod = their_learner(src, "icq_learner")
    args = their_args(
        N,
        K,
        S,
        mixing_embed_dim=cfg.mixer_embed,
        lr=5e-4,
        critic_lr=1e-4,
        optim_alpha=0.99,
        optim_eps=1e-5,
        gamma=cfg.gamma,
        td_lambda=0.8,
    )
    learner = mod.ICQLearner(OurActors(up.nets.actor, b), scheme(S, O, K), NO_LOGGER, args)
    copy_weights(mc.online, learner.critic, learner.mixer)
    copy_weights(mc.target, learner.target_critic, learner.target_mixer)
    got: dict[str, list[torch.Tensor]] = {}
    record_instead_of_step(learner.critic_optimiser, learner.critic_params, got, "critic")
    record_instead_of_step(learner.mixer_optimiser, learner.mixer_params, got, "mixer")
    record_instead_of_step(learner.agent_optimiser, learner.agent_params, got, "agent")
    up.nets.actor.zero_grad()
    learner.train(episodes(b), t_env=0, log=None)
    # ours in their order: utilities (body, value, advantage), then the mixer's
    dc = relative(our_critic, got["critic"] + got["mixer"])
    da = relative(our_actor, got["agent"])
    print(f"seed {seed}: critic gradient rel {dc:.2e}, actor gradient rel {da:.2e}")
    return max(dc, da)


if __name__ == "__main__":
    sys.exit(seeded_check(__doc__, "CFCQL's discrete/src directory", one_seed))
