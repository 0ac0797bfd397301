"""Behaviour cloning through the project's own actors and evaluation: is a failure the
pipeline's (observations, actors, environment) or the learning algorithm's?

Trains the actors PLCQL trains (``ContinuousActors``, CFCQL's input BatchNorm by
default) by the squared error to the dataset's actions, then plays the task with the
deterministic actors exactly as a training run's evaluation does
(``plcql_ray.evaluation.rollout_returns``), and prints the mean return, its standard
error and the normalised score against the dataset card's references.

    python experiments/scripts/bc_check.py DATASET_DIR [--steps 2000] [--episodes 50]
        [--batch 1024] [--lr 1e-3] [--seed 0] [--no-batch-norm]

DATASET_DIR is a built dataset (``python -m plcql_ray.data list`` shows the cache). On
mpe/spread-omar-n12 (December 17, 2,000 steps, 50 episodes) it scored 32.2 on medium
(data 52.0) and 20.4 on medium-replay (data 30.0), where PLCQL ends near -63 and -50:
README, Results. Continuous-action tasks only.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import ContinuousActors
from plcql_ray.core.spec import AgentSpec
from plcql_ray.data.reader import load_arrays, load_card
from plcql_ray.evaluation import rollout_returns


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-batch-norm", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    card = load_card(a.dataset)
    spec = AgentSpec.from_card(card)
    if spec.discrete:
        raise SystemExit(f"{a.dataset}: {card.task} has discrete actions; this check is "
                         "for continuous ones")
    arr = load_arrays(a.dataset, columns=["obs", "actions"])
    obs = torch.as_tensor(arr["obs"]).float()
    act = torch.as_tensor(arr["actions"]).float()
    bn = not a.no_batch_norm
    print(f"{card.task} {card.quality}: {len(obs)} transitions, {spec.n_agents} agents, "
          f"mean |a| {float(act.abs().mean()):.3f}")
    torch.manual_seed(a.seed)
    actor = ContinuousActors(spec, (64, 64), batch_norm=bn)
    opt = torch.optim.Adam(actor.parameters(), lr=a.lr)
    g = torch.Generator().manual_seed(a.seed)
    t0 = time.perf_counter()
    for i in range(a.steps):
        idx = torch.randint(0, len(obs), (a.batch,), generator=g)
        pred, _ = actor(obs[idx])
        loss = ((pred - act[idx]) ** 2 * actor.mask).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i % 500 == 0 or i == a.steps - 1:
            print(f"step {i}: squared error {loss.item():.5f}", flush=True)
    train_s = time.perf_counter() - t0
    cfg = CoreConfig(input_norm="batch" if bn else "none", actor_hidden=(64, 64))
    returns, _ = rollout_returns(card.task, spec, cfg, actor.state_dict(), a.episodes,
                                 1000003 + a.seed)
    r = np.asarray(returns)
    mean, se = float(r.mean()), float(r.std(ddof=1) / np.sqrt(len(r)))
    score = card.normalised_score(mean)
    span = None if score is None else card.normalised_score(mean + se) - score
    print(f"behaviour cloning on {card.task} {card.quality}: return {mean:.1f} ± {se:.1f} "
          f"(standard error, {len(r)} episodes)"
          + ("" if score is None else f", normalised {score:.1f} ± {span:.1f}")
          + f"; {a.steps} steps in {train_s:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
