"""Our ``omar`` actor step against OMAR's own code (ling-pan/OMAR, ``algorithms/maddpg.py``,
``MATD3`` with ``omar=1``) on a one-agent task, where OMAR's per-agent critic Q_i(o_i,
a_i) and our centralised critic are the same function: the same weights (their critic
and policy copied into ours), the same batch and the same Gaussian draws of the
zeroth-order search give the same actor gradient (docs/algorithm.md, "Baselines").

Their class is imported from a checkout given on the command line and run unchanged for
one update at MPE's settings (observations of 18, 2 action entries, batch 256, hidden
64, ``omar_coe`` 0.7 so that both the imitation and the Q term count, 3 rounds of 10
samples, sigma 2.0, alpha 1.0; the input BatchNorms in training mode, which
``input_norm: batch`` reproduces). Their update steps the critic first; the actor step
is taken from the moment their policy's gradient is clipped: the critic as it then is,
the policy's gradient before clipping, and the search's draws, recorded as their
``torch.distributions.Normal`` makes them and replayed to our search. Get their code with
the search tool's fetch (github:ling-pan/OMAR) and `git --git-dir=<mirror> archive HEAD
algorithms utils | tar -x -C "$SCRATCH"`; it is only imported, never copied.

    python experiments/diagnostics/scripts/omar_against_omar_code.py OMAR_DIR [--seeds 3]

Prints, per seed, the norms of their policy gradient and ours and the largest relative
difference over the parameters; exits 1 if any is above 1e-4.
"""

from __future__ import annotations

import copy
import sys
import types

import torch
from cfcql_code import copy_twin_critic  # this directory's helpers
from seeded_check import seeded_check

from plcql_ray.core import baselines
from plcql_ray.core.batch import Batch, encode_actions
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

OBS, ACT, B, M = 18, 2, 256, 10


def load_matd3(src: str):
    """Their ``MATD3``, with their unconditional CUDA tensors and calls made CPU ones."""
    sys.modules.setdefault(
        "tensorboardX", types.SimpleNamespace(SummaryWriter=lambda *a, **k: None)
    )
    if src not in sys.path:
        sys.path.insert(0, src)
    torch.Tensor.cuda = lambda self, *a, **k: self
    torch.cuda.FloatTensor = torch.FloatTensor
    from algorithms.maddpg import MATD3  # their class, unchanged

    return MATD3


class RecordedNormal(torch.distributions.Normal):
    """torch's Normal, recording each sample's standard-normal draws. The samples (M, B, A)
    are laid out as (B, M, A) in memory: their code permutes them to (B, M, A), clamps and
    calls ``.view``, which the torch of their time allowed on its clamp's output and
    today's (whose clamp keeps the input's strides) allows only on this layout."""

    draws: list[torch.Tensor] = []

    def sample(self, sample_shape=(1,)):
        eps = torch.randn(self.loc.shape[0], sample_shape[0], self.loc.shape[1])  # (B, M, A)
        RecordedNormal.draws.append(eps)
        x = self.loc[:, None] + self.scale[:, None] * eps  # (B, M, A), contiguous
        return x.permute(1, 0, 2)  # (M, B, A), stored as (B, M, A)


def copy_into_ours(critic, policy, up: PLCQLUpdater) -> None:
    """Their twin critic (fc1-3, fc4-6, one input BatchNorm) and policy (fc1-3 with tanh,
    an input BatchNorm) into our one-agent ensemble and actor."""
    twins = ((critic.fc1, critic.fc2, critic.fc3), (critic.fc4, critic.fc5, critic.fc6))
    copy_twin_critic(twins, up.nets.critic, OBS, 1, ACT, norm=critic.in_fn)
    with torch.no_grad():
        net = up.nets.actor.net
        net.obs_norm.weight.copy_(policy.in_fn.weight[None])
        net.obs_norm.bias.copy_(policy.in_fn.bias[None])
        for layer, fc in zip(net.layers, (policy.fc1, policy.fc2, policy.fc3)):
            layer.weight[0].copy_(fc.weight.T)
            layer.bias[0, 0].copy_(fc.bias)


def their_grads_as_ours(policy) -> list[torch.Tensor]:
    """Their policy's gradients in our actor's parameter order and shapes."""
    norm = [policy.in_fn.weight.grad[None], policy.in_fn.bias.grad[None]]
    return norm + [
        g
        for fc in (policy.fc1, policy.fc2, policy.fc3)
        for g in (fc.weight.grad.T[None], fc.bias.grad[None, None])
    ]


def one_seed(src: str, seed: int) -> float:
    MATD3 = load_matd3(src)
    torch.manual_seed(seed)
    theirs = MATD3(
        agent_init_params=[{"num_in_pol": OBS, "num_out_pol": ACT, "num_in_critic": OBS + ACT}],
        alg_types=["td3"],
        gamma=0.95,
        tau=0.01,
        lr=0.01,
        hidden_dim=64,
        discrete_action=False,
        gaussian_noise_std=0.1,
        agent_max_actions=[1.0],
        cql=True,
        cql_alpha=1.0,
        lse_temp=1.0,
        num_sampled_actions=M,
        cql_sample_noise_level=0.2,
        omar=True,
        omar_coe=0.7,
        omar_mu=0.0,
        omar_sigma=2.0,
        omar_num_samples=M,
        omar_num_elites=M,
        omar_iters=3,
        batch_size=B,
        env_id="simple_spread",
    )
    theirs.prep_training(device="cpu")
    agent = theirs.agents[0]
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, OBS, generator=g)
    acs = torch.rand(B, ACT, generator=g) * 2 - 1
    sample = (
        [obs],
        [acs],
        [torch.randn(B, generator=g)],
        [torch.randn(B, OBS, generator=g)],
        [torch.zeros(B)],
    )

    seen: dict = {}
    clip = torch.nn.utils.clip_grad_norm_

    def recording_clip(params, max_norm, *a, **k):  # their critic's call, then the policy's
        params = list(params)
        if params and params[0] is next(agent.policy.parameters()):
            seen["grads"] = [x.clone() for x in their_grads_as_ours(agent.policy)]
            seen["critic"] = copy.deepcopy(agent.critic)  # as the actor step used it
            seen["policy"] = copy.deepcopy(agent.policy)  # not stepped yet
        return clip(params, max_norm, *a, **k)

    torch.nn.utils.clip_grad_norm = recording_clip
    torch.distributions.Normal = RecordedNormal
    RecordedNormal.draws = []
    theirs.update(sample, 0)

    spec = AgentSpec.continuous(1, OBS, OBS, ACT, low=-1.0, high=1.0)
    cfg = CoreConfig(
        variant="omar",
        ensemble_size=2,
        input_norm="batch",
        omar_coe=0.7,
        omar_samples=M,
        omar_iters=3,
        omar_sigma=2.0,
        actor_reg=1e-3,
        critic_hidden=(64, 64),
        actor_hidden=(64, 64),
    )
    up = PLCQLUpdater(cfg, spec, seed=seed)
    copy_into_ours(seen["critic"], seen["policy"], up)
    draws = [e[None] for e in RecordedNormal.draws]  # (1, B, M, A) each, as ours draws
    real_randn = torch.randn

    def replay(*a, **k):  # our search's (1, B, M, A) draws, their values
        return draws.pop(0) if len(a) == 1 and len(a[0]) == 4 else real_randn(*a, **k)

    torch.randn = replay
    try:
        b = Batch(
            state=obs,
            obs=obs[:, None],
            actions=acs[:, None],
            reward=sample[2][0],
            next_state=sample[3][0],
            next_obs=sample[3][0][:, None],
            next_actions=acs[:, None],
            has_next=torch.ones(B, dtype=torch.bool),
            terminated=torch.zeros(B),
        )
        up.nets.zero_grad(set_to_none=True)
        loss, _ = baselines.OMAR().actor_loss(up, b, encode_actions(b.actions, spec))
        loss.backward()
    finally:
        torch.randn = real_randn
    mine = [p.grad for p in up.nets.actor.net.parameters()]
    rel = max(
        float((x - y).abs().max() / y.abs().max().clamp_min(1e-12))
        for x, y in zip(mine, seen["grads"])
    )
    norm = lambda gs: float(torch.sqrt(sum((x**2).sum() for x in gs)))  # noqa: E731
    print(
        f"seed {seed}: policy gradient norm theirs {norm(seen['grads']):.6f} ours "
        f"{norm(mine):.6f}; largest relative difference {rel:.2e}"
    )
    return rel


def main() -> int:
    return seeded_check(__doc__, "OMAR's checkout (with algorithms/ and utils/)", one_seed)


if __name__ == "__main__":
    sys.exit(main())
