"""Run an experiment's grid as Ray Tune trials of the RLlib ``PLCQL`` algorithm.

One Tuner for the whole grid (grid search over the cells, no search algorithm): Tune
runs as many trials at once as the cluster's resources allow, checkpoints each after
every evaluation, retries a failed trial from its last checkpoint (``FailureConfig``),
and ``--resume`` (``Tuner.restore``) continues an interrupted grid without rerunning the
finished trials. Each trial is exactly the algorithm ``python -m plcql_ray.train`` runs:
the same ``PLCQLConfig`` fields, with one evaluation at the end of every iteration of
``eval_every`` updates.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

from plcql_ray.algorithm.plcql import PLCQL
from plcql_ray.experiments.spec import GRID_FILE, Cell, Experiment

# DATA_CPUS: kept free outside every trial. Ray Data's tasks never run inside a trial's
# placement group, and the file listing asks for a whole CPU (the reserve `train` checks)
from plcql_ray.runstate import DATA_CPUS


def cell_config(cell: Cell, dataset: str):
    """The ``PLCQLConfig`` of one cell (what ``train`` would build from the same flags)."""
    from plcql_ray.algorithm import PLCQLConfig

    t = cell.trial
    return (
        PLCQLConfig()
        .dataset(dataset, task=cell.task, data_num_cpus=t["data_num_cpus"])
        .training(train_batch_size_per_learner=t["batch_size"],
                  updates_per_iteration=t["eval_every"], **cell.training)
        .learners(num_learners=t["num_learners"], num_gpus_per_learner=t["num_gpus_per_learner"],
                  num_cpus_per_learner=t["num_cpus_per_learner"])
        .debugging(seed=cell.seed)
        .evaluation_plcql(interval=1, episodes=t["eval_episodes"], workers=t["eval_workers"],
                          num_cpus=t["eval_num_cpus"], seed=t["eval_seed"])
    )


def _from_param_space(config):
    """A trial's config as Tune passes it ({"cell": {..., "dataset": PATH}}) -> PLCQLConfig."""
    if isinstance(config, dict) and "cell" in config:
        return cell_config(Cell.from_dict(config["cell"]), config["cell"]["dataset"])
    return config


def footprint(cfg) -> dict[str, float]:
    """CPUs and GPUs one trial holds (its placement group), for the compute column."""
    pgf = PLCQL.default_resource_request(cfg)
    cpus = sum(b.get("CPU", 0.0) for b in pgf.bundles)
    gpus = sum(b.get("GPU", 0.0) for b in pgf.bundles)
    return {"cpus": float(cpus), "gpus": float(gpus)}


class ExperimentTrial(PLCQL):
    """``PLCQL`` built from one experiment cell; reports the cell with every result."""

    def __init__(self, config=None, **kwargs):
        t0 = time.perf_counter()
        self._cell = Cell.from_dict(config["cell"]) if isinstance(config, dict) and \
            "cell" in config else None
        cfg = _from_param_space(config)
        self._footprint = footprint(cfg)
        if cfg.num_learners == 0 and cfg.num_gpus_per_learner == 0:
            # the learner runs in this process: one thread per CPU the trial holds for it
            import torch

            torch.set_num_threads(max(1, int(cfg.num_cpus_for_main_process or 1)))
        super().__init__(config=cfg, **kwargs)
        # building the algorithm (data read, speed measurement, compilation) in this
        # process; with Tune's time_total_s it is the trial's compute
        self._setup_s = time.perf_counter() - t0

    @classmethod
    def default_resource_request(cls, config):
        return super().default_resource_request(_from_param_space(config))

    def step(self):
        result = super().step()
        if self._cell is not None:
            c = self._cell
            result["experiment"] = {
                "cell": c.name, "task": c.task, "quality": c.quality, "label": c.label,
                "seed": c.seed, "iterations": c.trial["num_updates"] // c.trial["eval_every"],
                "setup_s": self._setup_s, **self._footprint}
        return result


def machine_description() -> str:
    """The CPU (and GPU) this grid runs on, for the report."""
    import platform

    import torch

    from plcql_ray.core.speed import probe_hardware

    hw = probe_hardware("cpu")
    gpu = f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ""
    return (f"{hw.name} ({os.cpu_count()} CPUs, torch kernels {hw.capability}){gpu}, "
            f"{platform.system()} {platform.machine()}, torch {torch.__version__}")


def _stop(trial_id: str, result: dict[str, Any]) -> bool:
    """A trial ends after its own number of iterations (budgets differ per task)."""
    exp = result.get("experiment") or {}
    return result.get("training_iteration", 0) >= exp.get("iterations", math.inf)




def concurrent_trials(cluster_cpus: float, per_trial_cpus: float) -> int:
    """Trials at once on a cluster of ``cluster_cpus``: every trial's placement group fits
    and one CPU stays outside them all, or Ray Data's read tasks (which never run inside a
    trial's group) wait forever and every trial hangs at its start."""
    n = int((cluster_cpus - DATA_CPUS) // per_trial_cpus) if per_trial_cpus > 0 else 1
    if n < 1:
        from plcql_ray.core.config import ConfigError

        raise ConfigError(
            f"resources: one trial needs {per_trial_cpus:g} CPUs plus {DATA_CPUS:g} for its "
            f"data tasks; the cluster has {cluster_cpus:g} CPUs. Use fewer learners or "
            "evaluation workers per trial (trial: num_learners, eval_workers)")
    return n


def run_experiment(exp: Experiment, out: Path, *, address: str | None = None,
                   resume: bool = False, verbose: int = 1,
                   max_concurrent: int | None = None, resume_or_start: bool = False,
                   verify: str = "full") -> Path:
    """Run (or continue) the grid; returns Tune's experiment directory.

    ``resume``: continue the grid in ``out`` (refused when there is none);
    ``resume_or_start``: continue it if it is there, else start it. Every dataset is
    verified once (``verify``: full, size or none; rows checked unless none) before any
    trial starts."""
    from ray import tune
    from ray.tune import CheckpointConfig, FailureConfig, RunConfig

    from plcql_ray import ray_setup
    from plcql_ray.data.cache import ensure_dataset

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    exp_dir = (out / exp.name).resolve()
    grid_file = out / GRID_FILE
    if resume and not resume_or_start and not grid_file.exists():
        from plcql_ray.core.config import ConfigError

        raise ConfigError(f"--resume: {out} holds no grid of {exp.name} to resume "
                          f"({GRID_FILE} missing; check --output, or use --resume-or-start "
                          "to start it there)")
    resume = resume or resume_or_start
    if resume and grid_file.exists():
        before = json.loads(grid_file.read_text())
        def key(c: dict) -> str:
            return json.dumps(c, sort_keys=True)

        now = [c.to_dict() for c in exp.cells]
        # as sets: grids started before the seed-major cell order resume unchanged
        if sorted(map(key, before.get("cells") or [])) != sorted(map(key, now)):
            from plcql_ray.core.config import ConfigError

            raise ConfigError(f"{grid_file}: the experiment file changed since this grid "
                              f"started ({exp.path}); resume it unchanged or use a new "
                              "--output")
        if _all_finished(exp, exp_dir):
            # nothing to run: no Ray start-up, no Tune restore (the report is rewritten)
            print(f"{exp_dir}: all {len(exp.cells)} trials finished; nothing to resume",
                  flush=True)
            return exp_dir
    # datasets first, in this process: trials never build the same dataset at once
    datasets: dict[tuple[str, str], str] = {}
    for c in exp.cells:
        key = (c.task, c.quality)
        if key not in datasets and c.trial.get("dataset"):
            datasets[key] = c.trial["dataset"]
        elif key not in datasets:
            datasets[key] = str(ensure_dataset(
                c.task, c.quality, seed=c.trial["dataset_seed"],
                scale=c.trial["dataset_scale"], progress=verbose > 0))
    from plcql_ray.data.verify import verify_grid_datasets

    verify_grid_datasets(datasets.values(), verify,  # once per dataset, not per trial
                         log=lambda m: verbose and print(m, flush=True))
    testbed = exp.protocol.name == "testbed"
    if testbed:  # in-process core trials: one CPU each
        from plcql_ray.envs import get_task
        from plcql_ray.experiments.testbed import _tune_trainable, testbed_training

        for c in exp.cells:
            testbed_training(c.training).validate(get_task(c.task).spec.n_agents)
        per_trial, trainable = 1.0, _tune_trainable()
    else:
        configs = [cell_config(c, datasets[(c.task, c.quality)]) for c in exp.cells]
        for cfg in configs:  # every cell's own checks (variant against the data's agents)
            cfg.check()
        per_trial, trainable = max(footprint(cfg)["cpus"] for cfg in configs), ExperimentTrial
    grid_file.write_text(json.dumps({
        "name": exp.name, "file": exp.path, "protocol": exp.protocol.name,
        "protocol_describe": exp.protocol.describe, "started": time.time(),
        "machine": machine_description(),
        "datasets": {f"{t}|{q}": p for (t, q), p in datasets.items()},
        "cells": [c.to_dict() for c in exp.cells]}, indent=1))

    os.environ.setdefault("RAY_DATA_DISABLE_PROGRESS_BARS", "1")
    # a checkpoint per evaluation is the point here, not a bottleneck worth a warning
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    # a local instance: the physical cores for trials (at least one trial's group), plus
    # the CPU outside every group for Ray Data's tasks
    ray_setup.connect(address, local_cpus=int(math.ceil(
        max(os.cpu_count() or 2, per_trial) + DATA_CPUS)))
    import ray

    fits = concurrent_trials(float(ray.cluster_resources().get("CPU", 0.0)), per_trial)
    at_once = min(fits, max_concurrent) if max_concurrent else fits
    print(f"{len(exp.cells)} trials, {at_once} at once ({per_trial:g} CPUs each, "
          f"{DATA_CPUS:g} kept for data tasks)", flush=True)
    param_space = {"cell": tune.grid_search(
        [{**c.to_dict(), "dataset": datasets[(c.task, c.quality)]} for c in exp.cells])}
    max_failures = max(c.trial["max_failures"] for c in exp.cells)
    if resume and tune.Tuner.can_restore(str(exp_dir)):
        print(f"resuming {exp_dir}: finished trials are kept, the rest continue from "
              "their last checkpoint", flush=True)
        tuner = tune.Tuner.restore(str(exp_dir), trainable=trainable,
                                   param_space=param_space, resume_errored=True,
                                   restart_errored=False)
    else:
        if exp_dir.exists() and any(exp_dir.iterdir()) and not resume:
            from plcql_ray.core.config import ConfigError

            raise ConfigError(f"--output {out}: {exp_dir.name}/ exists (use --resume to "
                              "continue it)")
        tuner = tune.Tuner(
            trainable,
            param_space=param_space,
            tune_config=tune.TuneConfig(max_concurrent_trials=at_once,
                                        trial_name_creator=_trial_name,
                                        trial_dirname_creator=_trial_name,
                                        # testbed trials take seconds: one process per
                                        # slot for the whole grid, not one per trial
                                        reuse_actors=testbed),
            run_config=RunConfig(
                name=exp.name, storage_path=str(out.resolve()), stop=_stop,
                failure_config=FailureConfig(max_failures=max_failures),
                checkpoint_config=CheckpointConfig(checkpoint_frequency=1, num_to_keep=1,
                                                   checkpoint_at_end=True),
                verbose=verbose),
        )
    tuner.fit()
    return exp_dir


def _all_finished(exp: Experiment, exp_dir: Path) -> bool:
    """Whether every cell of ``exp`` has a trial in ``exp_dir`` that ran all its
    iterations (as the report counts them)."""
    from plcql_ray.experiments.report import read_trial

    if not exp_dir.is_dir():
        return False
    done = {r.cell.name for p in exp_dir.glob("*/")
            if (r := read_trial(p)) is not None and r.finished}
    return all(c.name in done for c in exp.cells)


def _trial_name(trial) -> str:
    cell = Cell.from_dict(trial.config["cell"])
    return f"{cell.name}_{trial.trial_id.split('_')[-1]}"
