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
from types import SimpleNamespace

import torch
from seeded_check import seeded_check  # this directory's helper

from plcql_ray.core.batch import Batch, encode_actions, random_batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

N, S, O, K, B = 3, 12, 8, 5, 64


class OurActors:
    """Their controller's interface on our actors: per step, the agents' action
    probabilities (illegal actions at 0, as their ``mask_before_softmax``)."""

    def __init__(self, up: PLCQLUpdater, b: Batch):
        self.up, self.b = up, b

    def parameters(self):
        return self.up.nets.actor.parameters()

    def init_hidden(self, bs: int) -> None:
        pass

    def forward(self, batch, t: int) -> torch.Tensor:
        assert t == 0
        return torch.softmax(self.up.nets.actor(self.b.obs, self.b.legal), -1)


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


def episodes(b: Batch) -> dict[str, torch.Tensor]:
    """Each transition as a two-step episode, in their buffer's layout."""
    two = lambda x, y: torch.stack([x, y], dim=1)  # noqa: E731
    return {
        "state": two(b.state, b.next_state),
        "obs": two(b.obs, b.next_obs),
        "actions": two(b.actions, b.next_actions)[..., None],
        "avail_actions": two(b.legal, b.next_legal).long(),
        "reward": two(b.reward, torch.zeros_like(b.reward))[..., None],
        "terminated": two(b.terminated, torch.zeros_like(b.terminated))[..., None],
        "filled": torch.ones((b.size, 2, 1)),
    }


def relative(ours: list[torch.Tensor], theirs: list[torch.Tensor]) -> float:
    num = max(float((x - y).abs().max()) for x, y in zip(ours, theirs))
    return num / max(float(y.abs().max()) for y in theirs)


def one_seed(src: str, seed: int) -> float:
    sys.path.insert(0, src)
    from learners.icq_learner import ICQLearner  # their code

    spec = AgentSpec.discrete_agents(N, S, O, K)
    cfg = CoreConfig(variant="maicq", reward_scale=1.0, actor_hidden=(64,))
    up = PLCQLUpdater(cfg, spec, seed=seed)
    b = random_batch(spec, B, seed=100 + seed)
    g = torch.Generator().manual_seed(seed)
    legal = torch.ones_like(b.legal)
    # one illegal action per agent in a third of the rows, never the data's own
    rows = torch.arange(B) % 3 == 0
    for i in range(N):
        bad = (b.actions[:, i] + 1 + torch.randint(0, K - 1, (B,), generator=g)) % K
        legal[rows, i, bad[rows]] = False
    next_legal = torch.ones_like(legal)
    b = Batch(
        **{
            **b.__dict__,
            "legal": legal,
            "next_legal": next_legal,
            "has_next": torch.ones(B, dtype=torch.bool),
        }
    )
    mc = up.nets.method_nets
    with torch.no_grad():  # a target unlike the online networks, as after some training
        for p in mc.target.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))

    # ours: the critic's and the actors' gradients from the same weights
    t = cfg.method.target(up, b)
    mc.online.zero_grad()
    ((mc.q_tot(b.state, b.obs, b.actions) - t.y).pow(2).mean()).backward()
    our_critic = [p.grad.clone() for p in mc.online.parameters()]
    up.nets.actor.zero_grad()
    loss, _ = cfg.method.actor_loss(up, b, encode_actions(b.actions, spec))
    loss.backward()
    our_actor = [p.grad.clone() for p in up.nets.actor.parameters()]

    # theirs, unchanged, on the same weights
    args = SimpleNamespace(
        n_agents=N,
        n_actions=K,
        state_shape=S,
        mixing_embed_dim=cfg.mixer_embed,
        lr=5e-4,
        critic_lr=1e-4,
        optim_alpha=0.99,
        optim_eps=1e-5,
        grad_norm_clip=1e12,
        gamma=cfg.gamma,
        td_lambda=0.8,
        learner_log_interval=10**9,
        target_update_interval=10**9,
        device="cpu",
    )
    scheme = {"state": {"vshape": S}, "obs": {"vshape": O}}
    logger = SimpleNamespace(log_stat=lambda *a, **k: None)
    learner = ICQLearner(OurActors(up, b), scheme, logger, args)
    copy_weights(mc.online, learner.critic, learner.mixer)
    copy_weights(mc.target, learner.target_critic, learner.target_mixer)
    grads: dict[str, list[torch.Tensor]] = {}

    def recorder(name, params):
        def step():
            grads[name] = [p.grad.clone() for p in params]

        return step

    learner.critic_optimiser.step = recorder("critic", learner.critic_params)
    learner.mixer_optimiser.step = recorder("mixer", learner.mixer_params)
    learner.agent_optimiser.step = recorder("agent", learner.agent_params)
    up.nets.actor.zero_grad()
    learner.train(episodes(b), t_env=0, log=None)
    # their parameter order: fc1, fc2, fc_v, fc3 and hyper_w_1, hyper_w_final, hyper_b_1, V
    c, m = grads["critic"], grads["mixer"]
    theirs_critic = c + m  # ours in the same order: body, value, advantage; the mixer's
    names = [n for n, _ in mc.online.named_parameters()]
    assert len(names) == len(theirs_critic), names
    dc = relative(our_critic, theirs_critic)
    da = relative(our_actor, grads["agent"])
    print(f"seed {seed}: critic gradient rel {dc:.2e}, actor gradient rel {da:.2e}")
    return max(dc, da)


if __name__ == "__main__":
    sys.exit(seeded_check(__doc__, "CFCQL's discrete/src directory", one_seed))
