"""Run an experiment's grid as Ray Tune trials of the RLlib ``PLCQL`` algorithm.

One Tuner per part of the grid (a grid search over its cells, no search algorithm): the
whole grid is one part, and each later ``--only`` or cell added to the file with
``--resume`` one more, all in one output and one report. Tune runs as many trials at once
as the cluster's resources allow, checkpoints each after every evaluation, retries a
failed trial from its last checkpoint (``FailureConfig``), and ``--resume``
(``Tuner.restore``) continues an interrupted part without rerunning the finished
trials. Each trial is exactly the algorithm ``python -m plcql_ray.train`` runs: the same
``PLCQLConfig`` fields, with one evaluation at the end of every iteration of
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
from plcql_ray.experiments.spec import GRID_FILE, Cell, Experiment, grid_parts

# DATA_CPUS: kept free outside every trial. Ray Data's tasks never run inside a trial's
# placement group, and the file listing asks for a whole CPU (the reserve `train` checks)
from plcql_ray.runstate import DATA_CPUS
from plcql_ray.storage import Output


def cell_config(cell: Cell, dataset: str):
    """The ``PLCQLConfig`` of one cell (what ``train`` would build from the same flags)."""
    from plcql_ray.algorithm import PLCQLConfig

    t = cell.trial
    return (
        PLCQLConfig()
        .dataset(dataset, task=cell.task, data_num_cpus=t["data_num_cpus"])
        .training(
            train_batch_size_per_learner=t["batch_size"],
            updates_per_iteration=t["eval_every"],
            **cell.training,
        )
        .learners(
            num_learners=t["num_learners"],
            num_gpus_per_learner=t["num_gpus_per_learner"],
            num_cpus_per_learner=t["num_cpus_per_learner"],
        )
        .debugging(seed=cell.seed)
        .evaluation_plcql(
            interval=1,
            episodes=t["eval_episodes"],
            workers=t["eval_workers"],
            num_cpus=t["eval_num_cpus"],
            seed=t["eval_seed"],
        )
    )


def _from_param_space(config):
    """A trial's config as Tune passes it ({"cell": {..., "dataset": PATH}}) -> PLCQLConfig."""
    if isinstance(config, dict) and "cell" in config:
        return cell_config(Cell.from_dict(config["cell"]), config["cell"]["dataset"])
    return config


def resolved_cell(config: dict[str, Any]) -> dict[str, Any]:
    """A trial's resolved PLCQL fields (for the trackers' parameters)."""
    from plcql_ray.train_run import resolved_training

    return resolved_training(_from_param_space(config))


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
        self._cell = (
            Cell.from_dict(config["cell"])
            if isinstance(config, dict) and "cell" in config
            else None
        )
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
                "cell": c.name,
                "task": c.task,
                "quality": c.quality,
                "label": c.label,
                "seed": c.seed,
                "iterations": c.trial["num_updates"] // c.trial["eval_every"],
                "setup_s": self._setup_s,
                **self._footprint,
            }
        return result


def machine_description() -> str:
    """The CPU (and GPU) this grid runs on, for the report."""
    import platform

    import torch

    from plcql_ray.core.speed import probe_hardware

    hw = probe_hardware("cpu")
    gpu = f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ""
    return (
        f"{hw.name} ({os.cpu_count()} CPUs, torch kernels {hw.capability}){gpu}, "
        f"{platform.system()} {platform.machine()}, torch {torch.__version__}"
    )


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
            "evaluation workers per trial (trial: num_learners, eval_workers)"
        )
    return n


def _cell_key(cell: dict[str, Any]) -> str:
    """A cell's settings as one comparable string: equal only for the same trial."""
    return json.dumps(cell, sort_keys=True)


def plan_parts(
    out: Path,
    before: dict[str, Any],
    exp: Experiment,
    file_cells: list[Cell],
    only: str | None = None,
    adopted: list[dict[str, Any]] | None = None,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(every part of the grid in ``out`` after this run, the parts to run now) for the
    selected ``exp.cells``, given the grid file written before (``{}``: a fresh start)
    and the part ``adopted`` from another output in this run (finished: never run).

    The parts to run: every part holding a selected cell that has not finished (it
    resumes whole), then a new part for the selected cells no part holds (``<name>`` for
    the first part, ``<name>-part<i>`` after it). A cell run before whose settings are
    no longer in ``file_cells`` is a ``ConfigError``."""
    from plcql_ray.core.config import ConfigError

    parts = (grid_parts(before) if before else []) + list(adopted or [])
    key = _cell_key
    known = {key(c.to_dict()) for c in file_cells}
    gone = [Cell.from_dict(c).name for c in before.get("cells") or [] if key(c) not in known]
    if gone:
        raise ConfigError(
            f"{out / GRID_FILE}: the experiment file changed since this grid "
            f"started ({exp.path}): {gone[0]}"
            + (f" (and {len(gone) - 1} more)" if len(gone) > 1 else "")
            + " ran with settings it no longer has; resume it unchanged, add "
            "cells only, or use a new --output"
        )
    by_name = {c.name: c for c in file_cells}
    selected = {c.name for c in exp.cells}
    held = {n for p in parts for n in p["cells"]}
    todo = [
        p
        for p in parts
        if not p.get("adopted_from")
        and not _all_finished([by_name[n] for n in p["cells"] if n in selected], out / p["dir"])
    ]
    new_cells = [c for c in exp.cells if c.name not in held]
    if new_cells:
        dir_name = exp.name
        if parts:  # a further part: the next free <name>-part<i>
            taken, i = {p["dir"] for p in parts}, len(parts) + 1
            while f"{exp.name}-part{i}" in taken or (out / f"{exp.name}-part{i}").exists():
                i += 1
            dir_name = f"{exp.name}-part{i}"
        elif (out / dir_name).exists() and any((out / dir_name).iterdir()):
            raise ConfigError(
                f"--output {out}: {dir_name}/ exists (use --resume to "
                "continue it, or to add the cells --only names)"
            )
        todo.append({"dir": dir_name, "only": only, "cells": [c.name for c in new_cells]})
        if adopted:  # the command that adopted those trials started this part
            todo[-1]["adopt"] = adopted[-1]["adopted_from"]
        parts.append(todo[-1])
    return parts, todo


def adopt_records(src: str | Path, exp: Experiment, file_cells: list[Cell], held: set[str]) -> list:
    """The finished trials recorded in ``src`` (a report's ``trials.jsonl``) of the
    selected ``exp.cells`` that no part in ``held`` has yet. A record of a cell the file
    has under other settings is a ``ConfigError`` naming it (it is another experiment);
    records of cells the file does not have, or not selected, are left out."""
    from plcql_ray.core.config import ConfigError
    from plcql_ray.experiments.report import TRIALS_FILE, read_records

    path = Path(src)
    if not path.is_file():
        raise ConfigError(
            f"--adopt {src}: no such file (a report's {TRIALS_FILE}: "
            f"results/experiments/<name>/{TRIALS_FILE}, or a published one "
            f"in docs/results/<purpose>/<name>/{TRIALS_FILE})"
        )
    by_name = {c.name: c for c in file_cells}
    selected = {c.name for c in exp.cells}
    chosen: dict[str, Any] = {}
    for r in read_records(path):
        mine = by_name.get(r.cell.name)
        if mine is None or r.cell.name not in selected or r.cell.name in held:
            continue
        if _cell_key(mine.to_dict()) != _cell_key(r.cell.to_dict()):
            changed = [
                f"{group}.{k}"
                for group in ("training", "trial")
                for a, b in [(getattr(mine, group), getattr(r.cell, group))]
                for k in sorted(set(a) | set(b))
                if a.get(k) != b.get(k)
            ]
            raise ConfigError(
                f"--adopt {src}: {r.cell.name} ran with other settings than "
                f"{exp.path} gives it ({', '.join(changed) or 'its cell'}); "
                "adopt only trials of the same experiment"
            )
        if r.cell.name in chosen:
            raise ConfigError(f"--adopt {src}: {r.cell.name} is recorded twice")
        if r.finished:
            chosen[r.cell.name] = r
    return [chosen[c.name] for c in exp.cells if c.name in chosen]


def run_experiment(
    exp: Experiment,
    out: Path | Output,
    *,
    address: str | None = None,
    resume: bool = False,
    verbose: int = 1,
    max_concurrent: int | None = None,
    resume_or_start: bool = False,
    verify: str = "full",
    only: str | None = None,
    file_cells: list[Cell] | None = None,
    adopt: str | Path | None = None,
) -> Path:
    """Run (or continue) the grid in ``out``; returns ``out``.

    ``exp.cells`` are the cells to run (``only``, the ``--only`` that selected them from
    the file's ``file_cells``; all of them by default). ``resume``: continue the grid in
    ``out`` (refused when there is none); ``resume_or_start``: continue it if it is
    there, else start it. A grid's output holds one or more *parts*, each one Tune
    experiment: resuming continues every unfinished part that holds a selected cell (a
    part resumes whole) and starts one more part for the selected cells no part holds
    yet (those a new ``--only`` names, or seeds and variants added to the file), so the
    report covers them all. A cell already run whose settings the file no longer has is
    refused. ``adopt``: a report's ``trials.jsonl`` whose finished trials of the selected
    cells join the grid as a part of their own and are not run again (same settings and
    the same dataset values, checked, or a ``ConfigError`` before anything is written).
    Every dataset is verified once (``verify``: full, size or none; rows checked unless
    none) before any trial starts."""
    output = out if isinstance(out, Output) else Output.of(out)
    _open_grid(output, exp.name, resume, resume_or_start, adopt)
    resume = resume or resume_or_start
    out = output.local
    grid_file = out / GRID_FILE
    file_cells = list(file_cells) if file_cells is not None else list(exp.cells)
    before = json.loads(grid_file.read_text()) if resume and grid_file.exists() else {}
    adopted, adopted_part = _adopt(adopt, exp, file_cells, before, out, only) if adopt else ([], [])
    parts, todo = plan_parts(out, before, exp, file_cells, only, adopted_part)
    by_name = {c.name: c for c in file_cells}
    if before and not todo and not adopted:
        # nothing to run: no Ray start-up, no Tune restore (the report is rewritten)
        print(f"{out}: all {len(exp.cells)} trials finished; nothing to resume", flush=True)
        return out
    run_cells = [by_name[n] for p in todo for n in p["cells"]]

    datasets = _grid_datasets(run_cells + [r.cell for r in adopted], verify, verbose)
    _check_adopted_data(adopted, datasets, adopt)
    testbed = exp.protocol.name == "testbed"
    per_trial, trainable = _trainable(run_cells, datasets, testbed)
    from plcql_ray.experiments.report import TRIALS_FILE, write_records

    if adopted:  # their records, in the part's own folder, before the grid file names it
        (out / adopted_part[0]["dir"]).mkdir(parents=True, exist_ok=True)
        write_records(adopted, out / adopted_part[0]["dir"] / TRIALS_FILE)
    _write_grid_file(grid_file, exp, before, datasets, file_cells, parts)
    output.push_top([f"{p['dir']}/{TRIALS_FILE}" for p in adopted_part])
    if not todo:
        print(f"{output}: every selected trial adopted; nothing to run", flush=True)
        return out
    exp.track.check()
    _run_parts(
        output,
        todo,
        by_name,
        datasets,
        per_trial,
        trainable,
        testbed,
        address=address,
        verbose=verbose,
        max_concurrent=max_concurrent,
        callbacks=exp.track.tune_callbacks(exp.name, resolve=None if testbed else resolved_cell),
    )
    output.pull()  # what the trials wrote to the storage, for the report
    return out


def _open_grid(output: Output, name: str, resume: bool, resume_or_start: bool, adopt) -> None:
    """Check the output and bring an object-storage grid's files here; a new grid into a
    used output, ``--resume`` of none, or ``--adopt`` into a grid without ``--resume``,
    is refused."""
    from plcql_ray.core.config import ConfigError

    output.check()
    if output.uri is not None:  # the grid's files as the storage holds them
        if not (resume or resume_or_start) and not output.is_empty():
            raise ConfigError(
                f"--output {output} exists and is not empty (use --resume to "
                "continue the grid there, or a new --output)"
            )
        output.pull()
    out = output.local
    out.mkdir(parents=True, exist_ok=True)
    grid_file = out / GRID_FILE
    if resume and not resume_or_start and not grid_file.exists():
        raise ConfigError(
            f"--resume: {output} holds no grid of {name} to resume "
            f"({GRID_FILE} missing; check --output, or use --resume-or-start "
            "to start it there)"
        )
    if adopt and not (resume or resume_or_start) and grid_file.exists():
        raise ConfigError(
            f"--adopt into {out}: it holds a grid already; add --resume to "
            "adopt into it, or use a new --output"
        )


def _write_grid_file(
    grid_file: Path,
    exp: Experiment,
    before: dict[str, Any],
    datasets: dict[tuple[str, str], str],
    file_cells: list[Cell],
    parts: list[dict[str, Any]],
) -> None:
    """The grid's own record (GRID_FILE): the file, its protocol, the machine, the datasets,
    the cells of every part in the file's order, the seeds' roles and the parts."""
    ran = {n for p in parts for n in p["cells"]}
    grid_file.write_text(
        json.dumps(
            {
                "name": exp.name,
                "file": exp.path,
                "protocol": exp.protocol.name,
                "protocol_describe": exp.protocol.describe,
                "started": before.get("started", time.time()),
                "machine": machine_description(),
                "datasets": {
                    **before.get("datasets", {}),
                    **{f"{t}|{q}": p for (t, q), p in datasets.items()},
                },
                # the cells of every part, in the file's order
                "cells": [c.to_dict() for c in file_cells if c.name in ran],
                "file_cells": [c.name for c in file_cells],  # what the report names as not run
                # which seeds chose the file's settings and which confirm them (report rows each)
                "seed_roles": {
                    **before.get("seed_roles", {}),
                    **{str(k): v for k, v in exp.seed_roles.items()},
                },
                "parts": parts,
            },
            indent=1,
        )
    )


def _adopt(
    adopt,
    exp: Experiment,
    file_cells: list[Cell],
    before: dict[str, Any],
    out: Path,
    only: str | None,
) -> tuple[list, list[dict[str, Any]]]:
    """``--adopt``: the report's finished records of the selected cells, and the grid part
    that holds them (none where nothing was adopted)."""
    earlier = grid_parts(before) if before else []
    adopted = adopt_records(adopt, exp, file_cells, held={n for p in earlier for n in p["cells"]})
    taken = {p["dir"] for p in earlier}
    name, i = f"{exp.name}-adopted", 2
    while name in taken or (out / name).exists():
        name, i = f"{exp.name}-adopted{i}", i + 1
    part = (
        [
            {
                "dir": name,
                "adopted_from": str(adopt),
                "only": only,
                "cells": [r.cell.name for r in adopted],
            }
        ]
        if adopted
        else []
    )
    print(
        f"--adopt {adopt}: {len(adopted)} finished trials of the selected cells adopted, not rerun",
        flush=True,
    )
    return adopted, part


def _grid_datasets(cells: list[Cell], verify: str, verbose: int) -> dict[tuple[str, str], str]:
    """Every (task, quality)'s dataset, built here where it is not cached (in this
    process: trials never build the same dataset at once), then verified once each."""
    from plcql_ray.data.cache import ensure_dataset
    from plcql_ray.data.verify import verify_grid_datasets

    datasets: dict[tuple[str, str], str] = {}
    for c in cells:
        key = (c.task, c.quality)
        if key not in datasets and c.trial.get("dataset"):
            datasets[key] = c.trial["dataset"]
        elif key not in datasets:
            datasets[key] = str(
                ensure_dataset(
                    c.task,
                    c.quality,
                    seed=c.trial["dataset_seed"],
                    scale=c.trial["dataset_scale"],
                    progress=verbose > 0,
                )
            )
    verify_grid_datasets(
        datasets.values(),
        verify,  # once per dataset, not per trial
        log=lambda m: verbose and print(m, flush=True),
    )
    return datasets


def _trainable(run_cells: list[Cell], datasets: dict[tuple[str, str], str], testbed: bool):
    """(CPUs per trial, the Tune trainable) with every cell's settings checked first."""
    if testbed and run_cells:  # in-process core trials: one CPU each
        from plcql_ray.envs import get_task
        from plcql_ray.experiments.testbed import testbed_training, tune_trainable

        for c in run_cells:
            testbed_training(c.training).validate(get_task(c.task).spec.n_agents)
        return 1.0, tune_trainable()
    if run_cells:
        configs = [cell_config(c, datasets[(c.task, c.quality)]) for c in run_cells]
        for cfg in configs:  # every cell's own checks (variant against the data's agents)
            cfg.check()
        return max(footprint(cfg)["cpus"] for cfg in configs), ExperimentTrial
    return 1.0, None


def _run_parts(
    output: Output,
    todo: list[dict[str, Any]],
    by_name: dict[str, Cell],
    datasets: dict[tuple[str, str], str],
    per_trial: float,
    trainable,
    testbed: bool,
    *,
    address: str | None,
    verbose: int,
    max_concurrent: int | None,
    callbacks: list | None = None,
) -> None:
    """One Tuner per part, one after the other: ``Tuner.restore`` where Tune's state is
    there (finished trials are kept, the rest continue from their last checkpoint), a
    new grid search over the part's cells where it is not."""
    from ray import tune
    from ray.tune import CheckpointConfig, FailureConfig, RunConfig

    from plcql_ray import ray_setup

    os.environ.setdefault("RAY_DATA_DISABLE_PROGRESS_BARS", "1")
    # a checkpoint per evaluation is the point here, not a bottleneck worth a warning
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    # a local instance: the physical cores for trials (at least one trial's group), plus
    # the CPU outside every group for Ray Data's tasks
    ray_setup.connect(
        address, local_cpus=int(math.ceil(max(os.cpu_count() or 2, per_trial) + DATA_CPUS))
    )
    import ray

    fits = concurrent_trials(float(ray.cluster_resources().get("CPU", 0.0)), per_trial)
    at_once = min(fits, max_concurrent) if max_concurrent else fits
    for part in todo:
        cells = [by_name[n] for n in part["cells"]]
        exp_dir, fs = output.tune_experiment(part["dir"])
        print(
            f"{part['dir']}: {len(cells)} trials"
            + (f" (--only {part['only']})" if part.get("only") else "")
            + f", {at_once} at once ({per_trial:g} CPUs each, {DATA_CPUS:g} kept for data "
            "tasks)",
            flush=True,
        )
        param_space = {
            "cell": tune.grid_search(
                [{**c.to_dict(), "dataset": datasets[(c.task, c.quality)]} for c in cells]
            )
        }
        if tune.Tuner.can_restore(exp_dir, storage_filesystem=fs):
            print(
                f"resuming {output}/{part['dir']}: finished trials are kept, the rest "
                "continue from their last checkpoint",
                flush=True,
            )
            tuner = tune.Tuner.restore(
                exp_dir,
                trainable=trainable,
                param_space=param_space,
                resume_errored=True,
                restart_errored=False,
                storage_filesystem=fs,
            )
        else:
            tuner = tune.Tuner(
                trainable,
                param_space=param_space,
                tune_config=tune.TuneConfig(
                    max_concurrent_trials=at_once,
                    trial_name_creator=_trial_name,
                    trial_dirname_creator=_trial_name,
                    # testbed trials take seconds: one process per
                    # slot for the whole grid, not one per trial
                    reuse_actors=testbed,
                ),
                run_config=RunConfig(
                    name=part["dir"],
                    storage_path=output.tune_storage()[0],
                    storage_filesystem=fs,
                    stop=_stop,
                    callbacks=callbacks or None,
                    failure_config=FailureConfig(
                        max_failures=max(c.trial["max_failures"] for c in cells)
                    ),
                    checkpoint_config=CheckpointConfig(
                        checkpoint_frequency=1, num_to_keep=1, checkpoint_at_end=True
                    ),
                    verbose=verbose,
                ),
            )
        tuner.fit()


def _check_adopted_data(
    adopted: list, datasets: dict[tuple[str, str], str], src: str | Path | None
) -> None:
    """Each adopted trial trained on the values this grid's dataset holds (the SHA-256 of
    the decoded values, from the cards), or a ``ConfigError`` naming both digests."""
    from plcql_ray.core.config import ConfigError
    from plcql_ray.experiments.report import dataset_digest

    here: dict[tuple[str, str], str | None] = {}
    for r in adopted:
        key = (r.cell.task, r.cell.quality)
        if key not in here:
            here[key] = dataset_digest(datasets[key], "content_sha256")
        if not r.dataset_sha256 or r.dataset_sha256 != here[key]:
            raise ConfigError(
                f"--adopt {src}: {r.cell.name} trained on data whose decoded values have "
                f"SHA-256 {r.dataset_sha256 or '(not recorded)'}; this grid's "
                f"{datasets[key]} has {here[key] or '(not recorded in its card)'}: not the "
                "same data, so the trial is not adopted (run it here instead)"
            )


def _all_finished(cells: list[Cell], exp_dir: Path) -> bool:
    """Whether every one of ``cells`` has a trial in ``exp_dir`` that ran all its
    iterations (as the report counts them)."""
    from plcql_ray.experiments.report import read_trial

    if not cells:
        return True
    if not exp_dir.is_dir():
        return False
    done = {
        r.cell.name for p in exp_dir.glob("*/") if (r := read_trial(p)) is not None and r.finished
    }
    return all(c.name in done for c in cells)


def _trial_name(trial) -> str:
    cell = Cell.from_dict(trial.config["cell"])
    return f"{cell.name}_{trial.trial_id.split('_')[-1]}"
