"""``run FILE --plan``: every trial of a grid with its estimated cost, before anything
starts.

Costs are measured here, on this machine, in the same run: for each distinct learner
(task and PLCQL fields, seeds aside) a few updates at the trial's batch size and the
task's shapes (``bench.time_update``: eager float32 on one thread, as a trial runs
without compilation; a compiled trial is faster), and, per task and
actor shape, one evaluation of a fresh actor as the trials play it (after a warm-up
episode). A trial's estimate is

    updates x seconds per update + evaluations x episodes x seconds per episode

in CPU-hours (one core, what a trial holds for its learner), or GPU-hours where the
plan runs with ``device='cuda'``. The total and the wall-clock time at the grid's
concurrency follow.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from typing import Any

from plcql_ray.experiments.spec import Cell, Experiment


@dataclass(frozen=True)
class TrialCost:
    cell: Cell
    s_per_update: float
    s_per_episode: float
    hours: float


def _spec_for(task: str, core):
    from plcql_ray.core.spec import AgentSpec
    from plcql_ray.envs import get_task

    spec = AgentSpec.from_card(get_task(task).spec)
    if core.state_source == "obs":
        spec = replace(spec, state_dim=spec.n_agents * spec.obs_dim)
    return spec


def _core_config(cell: Cell):
    from plcql_ray.core.config import CoreConfig
    from plcql_ray.envs.registry import task_training_defaults

    kw = {**cell.training, "compile": False, "penalty_precision": "float32"}
    for k, v in task_training_defaults(cell.task).items():
        if kw.get(k) is None:
            kw[k] = v
    return CoreConfig.from_dict(kw)


def _episode_seconds(task: str, spec, core, episodes: int) -> float:
    """Seconds per episode of one evaluation of ``episodes`` episodes, as the trials play
    it (vectorised where the task is), after one warm-up episode (compilation, env
    start-up)."""
    from plcql_ray.core.networks import PLCQLNetworks
    from plcql_ray.evaluation import actor_outcomes

    nets = PLCQLNetworks(spec, core)
    state = nets.actor.state_dict()
    actor_outcomes(task, spec, core, state, 1, seed=0)
    t0 = time.perf_counter()
    actor_outcomes(task, spec, core, state, episodes, seed=0)
    return (time.perf_counter() - t0) / episodes


def _testbed_update_seconds(cell: Cell, iters: int) -> float:
    """Seconds per update of a testbed trial as it runs (data on the cached dataset)."""
    from plcql_ray.data.cache import ensure_dataset
    from plcql_ray.experiments.testbed import TestbedTrial

    ds = ensure_dataset(
        cell.task,
        cell.quality,
        seed=cell.trial["dataset_seed"],
        scale=cell.trial["dataset_scale"],
        progress=False,
    )
    tr = TestbedTrial(
        cell.task, str(ds), cell.training, cell.seed, batch_size=cell.trial["batch_size"]
    )
    tr.step(2)  # warm-up
    t0 = time.perf_counter()
    tr.step(max(5, iters * 4))
    return (time.perf_counter() - t0) / max(5, iters * 4)


def plan(exp: Experiment, device: str = "cpu", iters: int = 5) -> list[TrialCost]:
    """Measure each distinct learner once; cost every cell."""
    import torch

    from plcql_ray.bench import time_update

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    measured: dict[str, float] = {}
    episode_s: dict[str, float] = {}
    out = []
    try:
        for c in exp.cells:
            key = json.dumps(
                [c.task, c.training, c.trial["batch_size"]], sort_keys=True, default=str
            )
            t = c.trial
            # the evaluation's cost depends on the task, the actors and the episode count
            ekey = json.dumps(
                [
                    c.task,
                    c.training.get("actor_hidden"),
                    c.training.get("share_actor"),
                    t["eval_episodes"],
                ],
                default=str,
            )
            if exp.protocol.name == "testbed":  # in-process trials, exact evaluation
                if key not in measured:
                    measured[key] = _testbed_update_seconds(c, iters)
                upd = measured[key]
                out.append(TrialCost(c, upd, 0.0, t["num_updates"] * upd / 3600.0))
                continue
            if key not in measured or ekey not in episode_s:
                core = _core_config(c)
                spec = _spec_for(c.task, core)
            if key not in measured:
                r = time_update(core, spec, t["batch_size"], iters, 2, device)
                measured[key] = r["ms_per_update"] / 1e3
            if ekey not in episode_s:
                episode_s[ekey] = _episode_seconds(c.task, spec, core, t["eval_episodes"])
            upd, ep = measured[key], episode_s[ekey]
            evals = t["num_updates"] // t["eval_every"] if t["eval_every"] else 1
            secs = t["num_updates"] * upd + evals * t["eval_episodes"] * ep
            out.append(TrialCost(c, upd, ep, secs / 3600.0))
    finally:
        torch.set_num_threads(threads)
    return out


def format_plan(
    exp: Experiment, costs: list[TrialCost], at_once: int, device: str, machine: str
) -> str:
    unit = "GPU-h" if device.startswith("cuda") else "CPU-h"
    lines = [
        f"plan for {exp.name} ({len(costs)} trials, protocol {exp.protocol.name}) on "
        f"{machine}, {device}:",
        f"  {'trial':58s} {'updates':>8s} {'ms/upd':>7s} {'s/episode':>9s} {unit:>7s}",
    ]
    for tc in costs:
        lines.append(
            f"  {tc.cell.name:58s} {tc.cell.trial['num_updates']:8d} "
            f"{1e3 * tc.s_per_update:7.1f} {tc.s_per_episode:9.3f} {tc.hours:7.2f}"
        )
    total = sum(tc.hours for tc in costs)
    lines.append(
        f"  total {total:.1f} {unit}; about {total / max(1, at_once):.1f} h of wall "
        f"clock at {at_once} trial(s) at once (estimates: eager float32 updates, "
        "one thread; data loading and start-up not counted)"
    )
    return "\n".join(lines)


def plan_dict(costs: list[TrialCost]) -> dict[str, Any]:
    return {
        "trials": [
            {
                "trial": tc.cell.name,
                "updates": tc.cell.trial["num_updates"],
                "s_per_update": tc.s_per_update,
                "s_per_episode": tc.s_per_episode,
                "hours": tc.hours,
            }
            for tc in costs
        ],
        "total_hours": sum(tc.hours for tc in costs),
    }
