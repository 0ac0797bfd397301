"""Train CFCQL's published continuous learner (thu-rllab/CFCQL, MATD3CC) on one of *our*
datasets and evaluate it in *our* env: is a failure ours, or the data's?

Their class is imported from a checkout given on the command line and run unchanged,
with the flags of `main.py --cql --cf_cql --central_critic` (lr 0.01 on spread, gamma
0.95, batch 1024, hidden 64, tau 0.01, 10 sampled actions, one actor update per 5 critic
updates). Get their code with the search tool's fetch (github:thu-rllab/CFCQL), then
`git --git-dir=<mirror> archive HEAD continuous | tar -x -C "$SCRATCH"`. It is only
imported to be measured, never copied into the project.

    python experiments/diagnostics/scripts/cfcql_code_on_dataset.py \
        CFCQL_CONTINUOUS_DIR DATASET_DIR [--rounds 300] [--eval-every 50] \
        [--episodes 100] [--alpha 1.0] [--seed 0]

One round is CFCQL's: 1 full update + 4 critic-only updates + a target update, so 300
rounds are our `small` protocol's 1,500 critic updates and 2,000 rounds CFCQL's 10,000.
CFCQL's central critic reads rews[0], agent 0's own reward (OMAR's MPE has
``shared_reward=False``), which is the default ``--reward agent0``. Prints, per
evaluation, the mean return over ``--episodes`` deterministic episodes, its normalised
score against the dataset card's references, and the fraction of action components
within 0.02 of the bound at 4,096 dataset observations (1.0: every actor saturated).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch
from cfcql_code import build_matd3cc  # this directory's helper

from plcql_ray.behaviour.rollout import task_env
from plcql_ray.data.reader import load_arrays, load_card
from plcql_ray.envs import get_task
from plcql_ray.envs.rollout import episode_returns


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("src", help="CFCQL's continuous/ directory")
    p.add_argument("data", help="one of our dataset directories (MPE, continuous)")
    p.add_argument("--rounds", type=int, default=300)
    p.add_argument("--eval-every", type=int, default=50)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--alpha", type=float, default=1.0)
    p.add_argument("--lr", type=float, default=0.01)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--reward",
        choices=("agent0", "team"),
        default="agent0",
        help="agent0: agent 0's own reward, what CFCQL trains on; "
        "team: the sum of the agents' rewards",
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--bn",
        choices=("batch", "fixed", "fixed-actors"),
        default="batch",
        help="batch: their input BatchNorm as published (batch statistics in "
        "every training call); fixed: frozen at the dataset's mean/var, "
        "what our input_norm=dataset does; fixed-actors: only the actors' "
        "(what our input_norm=batch does)",
    )
    p.add_argument(
        "--bn-affine",
        choices=("learned", "frozen"),
        default="learned",
        help="frozen: BatchNorm's scale and shift stay 1 and 0 (ours has none)",
    )
    p.add_argument("--json", help="write the evaluations here")
    a = p.parse_args()

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    np.random.seed(a.seed)
    card = load_card(a.data)
    if card.action_kind != "continuous":
        sys.exit(f"{a.data}: CFCQL's continuous learner needs continuous actions")
    arr = load_arrays(a.data)
    N, n, O = arr["obs"].shape
    A = arr["actions"].shape[2]
    B = 1024
    agent = build_matd3cc(a.src, n, O, A, lr=a.lr, alpha=a.alpha, batch=B)
    if a.bn_affine == "frozen":
        nets = [
            agent.agent.critic,
            agent.agent.target_critic,
            *agent.agent.policys,
            *agent.agent.target_policys,
        ]
        for net in nets:
            net.in_fn.weight.requires_grad_(False)
            net.in_fn.bias.requires_grad_(False)
    if a.bn in ("fixed", "fixed-actors"):

        def freeze(net, x: np.ndarray) -> None:
            bn = net.in_fn
            bn.running_mean.copy_(torch.as_tensor(x.mean(0)))
            bn.running_var.copy_(torch.as_tensor(x.var(0)))
            bn.eval()
            bn.train = lambda mode=True: bn  # stays on the dataset's statistics

        crit_in = np.concatenate([arr["obs"].reshape(N, -1), arr["actions"].reshape(N, -1)], 1)
        if a.bn == "fixed":
            for net in (agent.agent.critic, agent.agent.target_critic):
                freeze(net, crit_in)
        for j in range(n):
            for net in (agent.agent.policys[j], agent.agent.target_policys[j]):
                freeze(net, arr["obs"][:, j])

    t = {k: torch.as_tensor(arr[k]) for k in ("obs", "actions", "next_obs", "next_actions")}
    rew = torch.as_tensor(arr["reward"] if a.reward == "team" else arr["agent_rewards"][:, 0])
    done = torch.as_tensor(arr["terminated"].astype(np.float32))
    gen = torch.Generator().manual_seed(a.seed)

    def sample():
        i = torch.randint(N, (B,), generator=gen)
        return (
            [t["obs"][i, j] for j in range(n)],
            [t["actions"][i, j] for j in range(n)],
            [rew[i] for _ in range(n)],
            [t["next_obs"][i, j] for j in range(n)],
            [done[i] for _ in range(n)],
            [t["next_actions"][i, j] for j in range(n)],
        )

    task = get_task(card.task)
    tenv = task_env(task)
    probe = t["obs"][torch.randperm(N, generator=gen)[:4096]]

    @torch.no_grad()
    def policy(obs, legal, rng):
        o = torch.as_tensor(obs, dtype=torch.float32)
        return np.stack([agent.agent.policys[j](o[j : j + 1])[0].numpy() for j in range(n)])

    @torch.no_grad()
    def saturation():
        acts = torch.stack([agent.agent.policys[j](probe[:, j]) for j in range(n)], 1)
        return float((acts.abs() > 0.98).float().mean())

    def evaluate(r: int, t0: float) -> dict:
        for pol in agent.agent.policys:
            pol.eval()
        ret = episode_returns(tenv, policy, a.episodes, seed=10_000 + a.seed)
        for pol in agent.agent.policys:
            pol.train()
        row = {
            "round": r,
            "critic_updates": 5 * r,
            "return_mean": float(ret.mean()),
            "return_sem": float(ret.std(ddof=1) / np.sqrt(len(ret))),
            "score": card.normalised_score(float(ret.mean())),
            "saturated": saturation(),
            "wall_s": round(time.perf_counter() - t0, 1),
        }
        print(json.dumps(row), flush=True)
        return row

    rows, t0 = [], time.perf_counter()
    rows.append(evaluate(0, t0))
    for r in range(1, a.rounds + 1):
        agent.update(sample(), 5 * r)
        for j in range(4):
            agent.update(sample(), 5 * r + j + 1, only_critic=True)
        agent.update_all_targets()
        if r % a.eval_every == 0 or r == a.rounds:
            rows.append(evaluate(r, t0))
    tenv.close()
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"data": a.data, "args": vars(a), "evaluations": rows}, f, indent=1)


if __name__ == "__main__":
    main()
