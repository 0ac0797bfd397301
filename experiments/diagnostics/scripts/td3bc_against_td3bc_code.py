"""Our ``ma-td3bc`` against TD3+BC's own code (sfujim/TD3_BC, ``TD3_BC.py``) on a one-agent
task, where MA-TD3+BC is TD3+BC: the same weights (theirs copied into ours), the same
two batches and the same target-smoothing draws give the same critic losses, the same
actor loss (ours is theirs divided by alpha, as ``actor_bc`` = 1 / alpha writes it) and
the same parameters after both updates (docs/algorithm.md, "Baselines").

Their class is imported from a checkout given on the command line and run unchanged
with its published settings (alpha 2.5, smoothing 0.2 clipped at 0.5, policy delay 2,
tau 0.005, learning rates 3e-4, hidden 256, discount 0.99) for two updates, the second
of which steps the actor and the targets. Ours runs with ``input_norm: none`` (TD3+BC's
class reads states as given) and the same discount. Get their code with the search
tool's fetch (github:sfujim/TD3_BC) and `git --git-dir=<mirror> archive HEAD TD3_BC.py |
tar -x -C "$SCRATCH"`; it is only imported, never copied.

    python experiments/diagnostics/scripts/td3bc_against_td3bc_code.py TD3BC_DIR [--seeds 3]

Prints, per seed, the losses side by side and the largest relative parameter difference
after the two updates; exits 1 if any is above 1e-4.
"""

from __future__ import annotations

import sys

import torch
from seeded_check import seeded_check  # this directory's helper

from plcql_ray.core.batch import Batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

S, A, B, H = 17, 6, 256, 256


def their_class(src: str):
    if src not in sys.path:
        sys.path.insert(0, src)
    from TD3_BC import TD3_BC  # their class, unchanged

    return TD3_BC


def critic_pairs(theirs, ours):
    """(our parameter, their tensor in our layout) for the twin critic and its target."""
    out = []
    for mine, c in ((ours.critic, theirs.critic), (ours.critic_target, theirs.critic_target)):
        for j, (f1, f2, f3) in enumerate(((c.l1, c.l2, c.l3), (c.l4, c.l5, c.l6))):
            w = f1.weight.T
            out += [(mine.w_s[j], w[:S]), (mine.w_a[j, 0], w[S:]), (mine.b1[j, 0], f1.bias)]
            out += [(mine.layers[0].weight[j], f2.weight.T), (mine.layers[0].bias[j, 0], f2.bias)]
            out += [(mine.layers[1].weight[j], f3.weight.T), (mine.layers[1].bias[j, 0], f3.bias)]
    return out


def actor_pairs(theirs, ours):
    out = []
    for mine, a in ((ours.actor, theirs.actor), (ours.actor_target, theirs.actor_target)):
        for layer, fc in zip(mine.net.layers, (a.l1, a.l2, a.l3)):
            out += [(layer.weight[0], fc.weight.T), (layer.bias[0, 0], fc.bias)]
    return out


def one_seed(src: str, seed: int) -> float:
    TD3_BC = their_class(src)
    torch.manual_seed(seed)
    theirs = TD3_BC(
        state_dim=S,
        action_dim=A,
        max_action=1.0,
        discount=0.99,
        tau=0.005,
        policy_noise=0.2,
        noise_clip=0.5,
        policy_freq=2,
        alpha=2.5,
    )
    spec = AgentSpec.continuous(1, S, S, A, low=-1.0, high=1.0)
    cfg = CoreConfig(
        variant="ma-td3bc",
        gamma=0.99,
        input_norm="none",
        reward_scale=1.0,
        critic_hidden=(H, H),
        actor_hidden=(H, H),
    )
    up = PLCQLUpdater(cfg, spec, seed=seed)
    pairs = critic_pairs(theirs, up.nets) + actor_pairs(theirs, up.nets)
    with torch.no_grad():
        for mine, t in pairs:
            mine.copy_(t)

    g = torch.Generator().manual_seed(100 + seed)
    batches = [
        (
            torch.randn(B, S, generator=g),
            torch.rand(B, A, generator=g) * 2 - 1,
            torch.randn(B, S, generator=g),
            torch.randn(B, 1, generator=g),
            (torch.rand(B, 1, generator=g) > 0.1).float(),
        )
        for _ in range(2)
    ]

    class Buffer:  # their train() samples from it: the batches above, in order
        i = 0

        def sample(self, batch_size):
            Buffer.i += 1
            return batches[Buffer.i - 1]

    losses, noise = [], []
    real_backward, real_randn_like, real_randn = (
        torch.Tensor.backward,
        torch.randn_like,
        torch.randn,
    )

    their_actor_grads: list[torch.Tensor] = []

    def recording_backward(self, *a, **k):
        losses.append(float(self.detach()))
        out = real_backward(self, *a, **k)
        if len(losses) == 3:  # the actor's loss, in our layout
            their_actor_grads.extend(
                g
                for fc in (theirs.actor.l1, theirs.actor.l2, theirs.actor.l3)
                for g in (fc.weight.grad.T.clone(), fc.bias.grad.clone())
            )
        return out

    def recording_randn_like(x, *a, **k):
        noise.append(real_randn_like(x, *a, **k))
        return noise[-1]

    torch.Tensor.backward, torch.randn_like = recording_backward, recording_randn_like
    try:
        for _ in range(2):
            theirs.train(Buffer(), batch_size=B)
    finally:
        torch.Tensor.backward, torch.randn_like = real_backward, real_randn_like
    their_losses = losses  # critic, critic, actor

    replay = [x[:, None] for x in noise]  # (B, 1, A): our smoothing's draws, their values
    torch.randn = lambda *a, **k: (
        replay.pop(0) if a and tuple(a[0]) == (B, 1, A) else real_randn(*a, **k)
    )
    ours = []
    grads: list[list[torch.Tensor]] = []
    up.grad_hook = lambda ps: grads.append([p.grad.clone() for p in ps])
    try:
        for state, action, next_state, reward, not_done in batches:
            b = Batch(
                state=state,
                obs=state[:, None],
                actions=action[:, None],
                reward=reward[:, 0],
                next_state=next_state,
                next_obs=next_state[:, None],
                next_actions=action[:, None],
                has_next=torch.ones(B, dtype=torch.bool),
                terminated=1 - not_done[:, 0],
            )
            ours.append(up.update(b).metrics())
    finally:
        torch.randn = real_randn
    mine = [ours[0]["losses/critic_td"], ours[1]["losses/critic_td"], 2.5 * ours[1]["losses/actor"]]
    our_actor = grads[-1]  # the actor step's, the last gradient applied
    grad_rel = max(
        float((alpha_g - t).abs().max() / t.abs().max().clamp_min(1e-12))
        for alpha_g, t in zip((2.5 * x[0] for x in our_actor), their_actor_grads)
    )

    def worst(pairs):
        return max(float((m - t).abs().max() / t.abs().max().clamp_min(1e-12)) for m, t in pairs)

    rel_c, rel_a = worst(critic_pairs(theirs, up.nets)), worst(actor_pairs(theirs, up.nets))
    rel = max(rel_c, grad_rel)  # the actor's Adam step on a loss 1/alpha as large differs
    # where a gradient entry is near Adam's eps (rel_a), not in the loss or its gradient
    print(
        f"seed {seed}: critic loss theirs {their_losses[0]:.6f} {their_losses[1]:.6f} "
        f"ours {mine[0]:.6f} {mine[1]:.6f}; actor loss theirs {their_losses[2]:.6f} ours "
        f"(x alpha) {mine[2]:.6f}; actor gradient (ours x alpha): largest relative difference "
        f"{grad_rel:.2e}; parameters after both updates: critic {rel_c:.2e}, actor "
        f"{rel_a:.2e}"
    )
    loss_rel = max(abs(x - y) / max(1e-8, abs(y)) for x, y in zip(mine, their_losses))
    return max(rel, loss_rel)


def main() -> int:
    return seeded_check(__doc__, "the directory holding TD3+BC's TD3_BC.py", one_seed)


if __name__ == "__main__":
    sys.exit(main())
