"""Our ``macql`` penalty against CFCQL's own MACQL (thu-rllab/CFCQL, ``MATD3CC`` with
``cf_cql=False``, its central critic): the same weights, the same batch and the same
sampled joint actions give the same conservative term (docs/algorithm.md, "Baselines").

Their class is imported from a checkout given on the command line and run unchanged
(one critic-only update at MPE spread's shapes: 3 agents, observations of 18, 2 action
entries, batch 256, hidden 64, 10 sampled joint actions, alpha 1.0, the input BatchNorm
in training mode). Our ``QEnsemble`` (E = 2, ``input_norm: batch``) takes their twin
critic's weights: their first layer on [state, a_1, ..., a_n] is our state block plus
the agents' action blocks. Their joint actions are drawn from torch's global generator;
the same draws, repeated from the same seed, are handed to our loss in place of our own
sampler. Get their code with the search tool's fetch (github:thu-rllab/CFCQL), then
`git --git-dir=<mirror> archive HEAD continuous | tar -x -C "$SCRATCH"`; it is only
imported, never copied into the project.

    python experiments/diagnostics/scripts/macql_against_cfcql.py CFCQL_CONTINUOUS_DIR \\
        [--seeds 3]

Prints, per seed, their alpha x CQL term and ours, the logsumexp half and the data half,
and the largest relative difference; exits 1 if any differs by more than 1e-4.
"""

from __future__ import annotations

import sys

import torch
from cfcql_code import build_matd3cc, copy_twin_critic  # this directory's helpers
from seeded_check import seeded_check  # this directory's helper

from plcql_ray.core import baselines
from plcql_ray.core.batch import Batch, encode_actions
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

N, OBS, ACT, B, M, ALPHA = 3, 18, 2, 256, 10, 1.0


def their_learner(src: str):
    """Their learner as MACQL (``cf_cql=False``), logging every step, no target smoothing."""
    return build_matd3cc(
        src,
        N,
        OBS,
        ACT,
        alpha=ALPHA,
        batch=B,
        logging_interval=1,
        no_log=False,
        cf_cql=False,
        action_noise_scale=0.0,
        cf_omar=False,
        sample_action_class="1-0-0",
        cf_pol=False,
    )


def one_seed(src: str, seed: int) -> float:
    g = torch.Generator().manual_seed(seed)
    obs = [torch.randn(B, OBS, generator=g) for _ in range(N)]
    acs = [torch.rand(B, ACT, generator=g) * 2 - 1 for _ in range(N)]
    rews = [torch.randn(B, generator=g)] * N
    next_obs = [torch.randn(B, OBS, generator=g) for _ in range(N)]
    dones = [torch.zeros(B)] * N
    next_acs = [torch.rand(B, ACT, generator=g) * 2 - 1 for _ in range(N)]

    torch.manual_seed(seed)
    theirs = their_learner(src)
    import algorithms.maddpg_cc as their_module  # importable once their_learner ran

    logged: dict[str, float] = {}
    their_module.log_and_print = lambda keys, values, *a, **k: logged.update(zip(keys, values))
    spec = AgentSpec.continuous(N, N * OBS, OBS, ACT, low=-1.0, high=1.0)
    cfg = CoreConfig(
        variant="macql",
        ensemble_size=2,
        input_norm="batch",
        alpha=ALPHA,
        cql_samples=M,
        critic_hidden=(64, 64),
    )
    up = PLCQLUpdater(cfg, spec, seed=seed)
    c = theirs.agent.critic  # before their step moves their weights
    twins = ((c.fc1, c.fc2, c.fc3), (c.fc4, c.fc5, c.fc6))
    copy_twin_critic(twins, up.nets.critic, N * OBS, N, ACT, norm=c.in_fn)

    torch.manual_seed(1000 + seed)  # their joint actions: one uniform draw per agent
    theirs.update((obs, acs, rews, next_obs, dones, next_acs), 0, only_critic=True)
    torch.manual_seed(1000 + seed)  # the same draws again, for our loss
    draws = [torch.FloatTensor(B * M, ACT).uniform_(-1, 1) for _ in range(N)]
    joint = torch.stack(draws, dim=1).reshape(B, M, N, ACT)  # row b * M + m
    logd = torch.full((B, M), N * ACT * float(torch.log(torch.tensor(0.5))))
    baselines.joint_samples = lambda up_, b_: (joint, logd)

    state = torch.cat(obs, dim=1)
    b = Batch(
        state=state,
        obs=torch.stack(obs, 1),
        actions=torch.stack(acs, 1),
        reward=rews[0],
        next_state=torch.cat(next_obs, 1),
        next_obs=torch.stack(next_obs, 1),
        next_actions=torch.stack(next_acs, 1),
        terminated=dones[0],
        has_next=torch.ones(B, dtype=torch.bool),
    )
    a = encode_actions(b.actions, spec)
    ours = cfg.method.critic_loss(up, b, a, torch.zeros(B))
    q_data = ours.q.mean(dim=1).sum() / 2  # the mean of the two members' data Q
    rel = abs(float(ours.penalty) - logged["cql_term"]) / max(1e-8, abs(logged["cql_term"]))
    print(
        f"seed {seed}: alpha x CQL term  theirs {logged['cql_term']:.6f}  ours "
        f"{float(ours.penalty):.6f}  (data Q theirs {logged['dataset_q_vals']:.6f} ours "
        f"{float(q_data):.6f}; LSE half theirs {logged['policy_qvals']:.6f})  "
        f"relative difference {rel:.2e}"
    )
    return rel


def main() -> int:
    return seeded_check(__doc__, "CFCQL's continuous/ directory", one_seed)


if __name__ == "__main__":
    sys.exit(main())
