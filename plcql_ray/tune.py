"""``python -m plcql_ray.tune SWEEP.yaml``: Optuna (TPE) + ASHA sweeps of PLCQL with Ray Tune.

Each (task, quality) entry of the sweep is an outer axis with its own Tuner and its own
Optuna search; every trial is the RLlib ``PLCQL`` algorithm of the trainer, evaluated in
the real environment each iteration, so ASHA stops on the normalised score (the mean
return where the dataset card has no reference returns). Writes per sweep:
``results.csv`` and ``results.md`` (every trial's parameters and score), per task
``best_<task>-<quality>.yaml`` (accepted by ``python -m plcql_ray.train --config``) and
Optuna's optimisation-history and parameter-importance plots. ``--resume`` continues an
interrupted sweep (``Tuner.restore``) without rerunning finished trials; failed trials
are retried from their last checkpoint (``FailureConfig``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from plcql_ray.core.config import ConfigError, check_fields, read_yaml_mapping
from plcql_ray.data.verify import VERIFY_MODES
from plcql_ray.defaults import SPEED_TRAINING
from plcql_ray.defaults import TRIAL_DEFAULTS as _TRIAL_DEFAULTS
from plcql_ray.paths import find_shipped, is_sweep, missing_shipped, results_location
from plcql_ray.storage import Output
from plcql_ray.tracking import Tracking, add_track_arguments

SEARCH_TYPES = ("loguniform", "uniform", "choice", "randint", "quniform")
DONE_FILE = "SWEEP_TASK_DONE"


@dataclass
class TaskEntry:
    task: str
    quality: str
    dataset: str | None = None
    search: dict[str, dict[str, Any]] = field(default_factory=dict)  # per-task overrides

    @property
    def name(self) -> str:
        return f"{self.task.replace('/', '-')}-{self.quality}"


@dataclass
class Sweep:
    name: str
    tasks: list[TaskEntry]
    search: dict[str, dict[str, Any]]
    num_samples: int = 8
    max_concurrent_trials: int = 2
    seed: int = 0
    scheduler: dict[str, Any] = field(default_factory=dict)
    trial: dict[str, Any] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)
    track: Tracking = field(default_factory=Tracking)  # MLflow / W&B (``track:``)


TRIAL_DEFAULTS = {k: v for k, v in _TRIAL_DEFAULTS.items() if k != "seed"}  # seed: sweep-wide
SCHEDULER_DEFAULTS = {"type": "asha", "grace_period": 1, "reduction_factor": 2}


def _check_space(name: str, spec: Any, where: str) -> None:
    check_fields([name], f"{where}: search")
    if not isinstance(spec, dict) or spec.get("type") not in SEARCH_TYPES:
        raise ConfigError(
            f"{where}: search.{name}: expected a mapping with type in "
            f"{SEARCH_TYPES}, found {spec!r}"
        )
    t = spec["type"]
    if t == "choice":
        if not isinstance(spec.get("values"), list) or not spec["values"]:
            raise ConfigError(f"{where}: search.{name}: 'choice' needs a non-empty 'values' list")
    else:
        lo, hi = spec.get("low"), spec.get("high")
        if not isinstance(lo, int | float) or not isinstance(hi, int | float) or lo >= hi:
            raise ConfigError(f"{where}: search.{name}: needs numeric low < high")
        if t == "loguniform" and lo <= 0:
            raise ConfigError(f"{where}: search.{name}: loguniform needs low > 0")


def load_sweep(path: str | Path) -> Sweep:
    """Parse and validate a sweep YAML (a path, or a shipped sweep's name such as
    ``mpe_spread``); every error names the file and the key."""
    try:
        path = find_shipped("configs", path)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    where = str(path)
    known = sorted(
        {
            "name",
            "tasks",
            "search",
            "num_samples",
            "max_concurrent_trials",
            "seed",
            "scheduler",
            "trial",
            "training",
            "defaults",
            "track",
        }
    )
    y = read_yaml_mapping(path, where, missing_shipped("configs", sweeps=True))
    if not is_sweep(y) and {"task", "quality"} & set(y):
        raise ConfigError(
            f"{where}: a training configuration (task:, no tasks:), not a "
            f"sweep; run it with plcql-train --config {path.stem}"
        )
    y = read_yaml_mapping(path, where, known=known)
    training = {**SPEED_TRAINING, **(y.get("training") or {})}
    if y.get("defaults"):  # a file of base training settings, relative to the sweep file
        base = yaml.safe_load((path.parent / y["defaults"]).read_text()) or {}
        # the jobs' speed settings ("auto") win over the base file's library defaults;
        # the sweep's own training mapping wins over both
        training = {**(base.get("training") or base), **SPEED_TRAINING, **(y.get("training") or {})}
    check_fields(training, f"{where}: training")
    search = dict(y.get("search") or {})
    for k, v in search.items():
        _check_space(k, v, where)
    tasks = []
    for i, t in enumerate(y.get("tasks") or []):
        if not isinstance(t, dict) or "task" not in t or "quality" not in t:
            raise ConfigError(f"{where}: tasks[{i}]: needs 'task' and 'quality'")
        extra = {k: v for k, v in t.items() if k not in ("task", "quality", "dataset")}
        for k, v in extra.items():
            _check_space(k, v, f"{where}: tasks[{i}]")
        tasks.append(TaskEntry(t["task"], t["quality"], t.get("dataset"), extra))
    if not tasks:
        raise ConfigError(f"{where}: 'tasks' must list at least one task")
    trial = {**TRIAL_DEFAULTS, **(y.get("trial") or {})}
    unknown = sorted(set(trial) - set(TRIAL_DEFAULTS))
    if unknown:
        raise ConfigError(
            f"{where}: trial key(s) {unknown} unknown; known: {sorted(TRIAL_DEFAULTS)}"
        )
    if trial["num_updates"] % trial["updates_per_iteration"]:
        raise ConfigError(
            f"{where}: trial.num_updates must be a multiple of trial.updates_per_iteration"
        )
    sched = {**SCHEDULER_DEFAULTS, **(y.get("scheduler") or {})}
    if sched["type"] not in ("asha", "none"):
        raise ConfigError(f"{where}: scheduler.type: expected 'asha' or 'none'")
    return Sweep(
        name=y.get("name", path.stem),
        tasks=tasks,
        search=search,
        num_samples=int(y.get("num_samples", 8)),
        max_concurrent_trials=int(y.get("max_concurrent_trials", 2)),
        seed=int(y.get("seed", 0)),
        scheduler=sched,
        trial=trial,
        training=training,
        track=Tracking.of(y.get("track"), f"{where}: track"),
    )


def _space(spec: dict[str, Any]):
    from ray import tune

    t = spec["type"]
    if t == "loguniform":
        return tune.loguniform(spec["low"], spec["high"])
    if t == "uniform":
        return tune.uniform(spec["low"], spec["high"])
    if t == "quniform":
        return tune.quniform(spec["low"], spec["high"], spec.get("q", 1))
    if t == "randint":
        return tune.randint(spec["low"], spec["high"])
    return tune.choice(spec["values"])


def trial_config(sweep: Sweep, entry: TaskEntry, dataset: str, searched: dict[str, Any]):
    """The PLCQLConfig of one trial (``searched`` may hold Tune search spaces)."""
    from plcql_ray.algorithm import PLCQLConfig

    tr = sweep.trial
    return (
        PLCQLConfig()
        .dataset(dataset, task=entry.task, data_num_cpus=tr["data_num_cpus"])
        .training(
            train_batch_size_per_learner=tr["batch_size"],
            updates_per_iteration=tr["updates_per_iteration"],
            **{**sweep.training, **searched},
        )
        .learners(
            num_learners=tr["num_learners"],
            num_gpus_per_learner=tr["num_gpus_per_learner"],
            num_cpus_per_learner=tr["num_cpus_per_learner"],
        )
        .debugging(seed=sweep.seed)
        .evaluation_plcql(
            interval=1,
            episodes=tr["eval_episodes"],
            workers=tr["eval_workers"],
            num_cpus=tr["eval_num_cpus"],
        )
    )


def _metric_for(card) -> tuple[str, str]:
    from plcql_ray.algorithm.plcql import EVAL_RESULTS

    if card.task.startswith("smax/"):  # SMAC's measure: the fraction of battles won
        return f"{EVAL_RESULTS}/win_rate", "win rate"
    if card.normalised_score(0.0) is not None:
        return f"{EVAL_RESULTS}/score_mean", "normalised score"
    return f"{EVAL_RESULTS}/return_mean", "mean return (no reference returns in the card)"


def task_dataset(sweep: Sweep, entry: TaskEntry) -> str:
    """The entry's dataset: its own path, or the task's cached dataset (built on first use)."""
    from plcql_ray.data.cache import ensure_dataset

    return entry.dataset or str(ensure_dataset(entry.task, entry.quality, seed=sweep.seed))


def run_task(
    sweep: Sweep, entry: TaskEntry, out: Output, resume: bool, dataset: str | None = None
) -> list[dict[str, Any]]:
    """One task's search; returns a row per trial."""
    from ray import tune
    from ray.tune import CheckpointConfig, FailureConfig, RunConfig
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search import ConcurrencyLimiter
    from ray.tune.search.optuna import OptunaSearch

    from plcql_ray.algorithm import PLCQL

    dataset = dataset or task_dataset(sweep, entry)
    space_specs = {**sweep.search, **entry.search}
    searched = {k: _space(v) for k, v in space_specs.items()}
    config = trial_config(sweep, entry, dataset, searched)
    trial_config(sweep, entry, dataset, {}).check()  # fixed fields; spaces are Tune's
    metric, metric_desc = _metric_for(config.dataset_card)
    iters = sweep.trial["num_updates"] // sweep.trial["updates_per_iteration"]
    exp_dir, fs = out.tune_experiment(entry.name)

    if resume and tune.Tuner.can_restore(exp_dir, storage_filesystem=fs):
        print(f"[{entry.name}] resuming the interrupted search in {out}/{entry.name}", flush=True)
        # param_space again: Tune stored object references (module classes) as placeholders
        tuner = tune.Tuner.restore(
            exp_dir,
            trainable=PLCQL,
            param_space=config,
            resume_errored=True,
            restart_errored=False,
            storage_filesystem=fs,
        )
    else:
        scheduler = None
        if sweep.scheduler["type"] == "asha":
            scheduler = ASHAScheduler(
                time_attr="training_iteration",
                max_t=iters,
                grace_period=sweep.scheduler["grace_period"],
                reduction_factor=sweep.scheduler["reduction_factor"],
            )
        search = ConcurrencyLimiter(
            OptunaSearch(seed=sweep.seed), max_concurrent=sweep.max_concurrent_trials
        )
        tuner = tune.Tuner(
            PLCQL,
            param_space=config,
            tune_config=tune.TuneConfig(
                metric=metric,
                mode="max",
                search_alg=search,
                scheduler=scheduler,
                num_samples=sweep.num_samples,
                trial_name_creator=_trial_name,
                trial_dirname_creator=_trial_name,
            ),
            run_config=RunConfig(
                name=entry.name,
                storage_path=out.tune_storage()[0],
                storage_filesystem=fs,
                stop={"training_iteration": iters},
                callbacks=sweep.track.tune_callbacks(f"{sweep.name}/{entry.name}") or None,
                failure_config=FailureConfig(max_failures=sweep.trial["max_failures"]),
                checkpoint_config=CheckpointConfig(
                    checkpoint_frequency=1, num_to_keep=1, checkpoint_at_end=True
                ),
                verbose=1,
            ),
        )
    grid = tuner.fit()
    rows = []
    for r in grid:
        cfg = r.config or {}
        m = r.metrics or {}
        score = _get(m, metric)
        rows.append(
            {
                "task": entry.task,
                "quality": entry.quality,
                "trial_id": m.get("trial_id"),
                **{k: cfg.get(k) for k in space_specs},
                "score": score,
                "metric": metric_desc,
                "iterations": m.get("training_iteration"),
                "stopped_early": (m.get("training_iteration") or 0) < iters,
                "error": str(r.error) if r.error else "",
            }
        )
    return rows, metric, space_specs, dataset


def _trial_name(trial) -> str:
    return f"plcql_{trial.trial_id}"


def _get(d: dict, dotted: str):
    cur: Any = d
    for part in dotted.split("/"):
        if not isinstance(cur, dict) or part not in cur:
            return d.get(dotted)
        cur = cur[part]
    return cur


def write_best_yaml(sweep: Sweep, entry: TaskEntry, rows, space_specs, dataset, path: Path):
    ok = [r for r in rows if r["score"] is not None and math.isfinite(r["score"])]
    if not ok:
        return None
    best = max(ok, key=lambda r: r["score"])
    doc = {
        "task": entry.task,
        "quality": entry.quality,
        **({"dataset": entry.dataset} if entry.dataset else {}),
        "num_updates": sweep.trial["num_updates"],
        "batch_size": sweep.trial["batch_size"],
        "training": {**sweep.training, **{k: best[k] for k in space_specs}},
    }
    header = (
        f"# best of {len(rows)} trials of sweep {sweep.name!r} on "
        f"{entry.task}/{entry.quality}: {best['metric']} {best['score']:.3f}\n"
        f"# python -m plcql_ray.train --config {path.name}\n"
    )
    path.write_text(header + yaml.safe_dump(doc, sort_keys=False))
    return best


def optuna_plots(rows, space_specs, out_dir: Path, title: str) -> list[Path]:
    """Optuna's optimisation history and parameter importances, from the finished trials."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

    def dist(spec):
        t = spec["type"]
        if t == "choice":
            return CategoricalDistribution(spec["values"])
        if t == "randint":
            return IntDistribution(spec["low"], spec["high"] - 1)
        return FloatDistribution(spec["low"], spec["high"], log=t == "loguniform")

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize", study_name=title)
    dists = {k: dist(v) for k, v in space_specs.items()}
    for r in rows:
        if r["score"] is None or not math.isfinite(r["score"]):
            continue
        study.add_trial(
            optuna.trial.create_trial(
                params={k: r[k] for k in space_specs}, distributions=dists, value=r["score"]
            )
        )
    written = []
    if len(study.trials) >= 1:
        ax = optuna.visualization.matplotlib.plot_optimization_history(study)
        p = out_dir / "optuna_history.png"
        ax.figure.savefig(p, dpi=100, bbox_inches="tight")
        plt.close(ax.figure)
        written.append(p)
    if len(study.trials) >= 2 and len(space_specs) >= 1:
        try:
            evaluator = optuna.importance.PedAnovaImportanceEvaluator()
            ax = optuna.visualization.matplotlib.plot_param_importances(study, evaluator=evaluator)
        except Exception:  # too few trials for PED-ANOVA: fall back to Optuna's default
            ax = optuna.visualization.matplotlib.plot_param_importances(study)
        p = out_dir / "optuna_importance.png"
        ax.figure.savefig(p, dpi=100, bbox_inches="tight")
        plt.close(ax.figure)
        written.append(p)
    return written


def write_tables(rows: list[dict[str, Any]], out: Path) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in sorted(
        rows,
        key=lambda r: (
            r["task"],
            r["quality"],
            -(r["score"] if isinstance(r["score"], float) and math.isfinite(r["score"]) else -1e30),
        ),
    ):
        lines.append("| " + " | ".join(fmt(r.get(k)) for k in keys) + " |")
    (out / "results.md").write_text("\n".join(lines) + "\n")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m plcql_ray.tune",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "sweep",
        help="sweep YAML (tune_configs/smoke.yaml) or a shipped sweep's name (smoke, mpe_spread)",
    )
    p.add_argument("--output", help="storage directory or URI (default results/sweeps/<name>)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted sweep (refused when --output holds none)",
    )
    p.add_argument(
        "--resume-or-start",
        action="store_true",
        help="continue the sweep in --output if there is one, else start it",
    )
    p.add_argument(
        "--verify",
        choices=VERIFY_MODES,
        default="full",
        help="check each task's dataset against its card once before any trial: "
        "full (SHA-256 and every row's values), size, none",
    )
    p.add_argument("--address", help="Ray cluster address (default: running cluster or local)")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="print the sweep as read (file, tasks, search space, trials, output) "
        "and exit; no Ray, no data read",
    )
    add_track_arguments(p)
    return p


def describe(sweep: Sweep, path: str, out: str) -> str:
    """The sweep as read, as YAML (``--dry-run``)."""
    record = {
        "sweep": sweep.name,
        "file": path,
        "output": out,
        "tasks": [
            {
                "task": t.task,
                "quality": t.quality,
                "dataset": t.dataset,
                **({"search": t.search} if t.search else {}),
            }
            for t in sweep.tasks
        ],
        "search": sweep.search,
        "num_samples": sweep.num_samples,
        "trials": sweep.num_samples * len(sweep.tasks),
        "max_concurrent_trials": sweep.max_concurrent_trials,
        "seed": sweep.seed,
        "scheduler": sweep.scheduler,
        "trial": sweep.trial,
        "training": sweep.training,
        "track": sweep.track.to_dict(),
    }
    return yaml.safe_dump(record, sort_keys=False)


def _open_output(out: Output, sweep, resume: bool, resume_or_start: bool) -> None:
    """Check the output and bring an object-storage sweep's files here (Tune's checkpoints
    stay there); a new sweep into a used output, or ``--resume`` of none, is refused."""
    out.check()
    if out.uri is not None and not (resume or resume_or_start) and not out.is_empty():
        raise ConfigError(
            f"--output {out} exists and is not empty (use --resume to "
            "continue the sweep there, or a new --output)"
        )
    out.pull()
    if (
        resume
        and not resume_or_start
        and not any((out.local / e.name).is_dir() for e in sweep.tasks)
    ):
        raise ConfigError(
            f"--resume: {out} holds no sweep of {sweep.name!r} to resume (check "
            "--output, or use --resume-or-start to start it there)"
        )


def _sweep_datasets(sweep, verify: str) -> dict[str, str]:
    """Every task's dataset, verified once, before any trial of any task starts."""
    from plcql_ray.data.verify import verify_grid_datasets

    datasets = {entry.name: task_dataset(sweep, entry) for entry in sweep.tasks}
    verify_grid_datasets(datasets.values(), verify, log=lambda m: print(m, flush=True))
    return datasets


def _trial_cpus(tr: dict[str, Any]) -> float:
    """CPUs of one trial: its placement group (trial actor, learners, evaluation workers),
    plus one CPU outside every group for its Ray Data tasks, which never run inside a
    group (Ray Data's file-listing task asks for a whole CPU)."""
    return (
        1
        + tr["eval_workers"] * tr["eval_num_cpus"]
        + tr["num_learners"] * tr["num_cpus_per_learner"]
        + max(1.0, tr["data_num_cpus"])
    )


def _run_tasks(
    sweep, out: Output, resume: bool, datasets: dict[str, str]
) -> list[dict[str, Any]] | None:
    """Each task's search in turn (a task finished earlier is skipped on resume), its best
    settings and plots written and pushed; the trials' rows, or None after an error."""
    all_rows: list[dict[str, Any]] = []
    state_file = out.local / "sweep_rows.json"
    done_rows = json.loads(state_file.read_text()) if (resume and state_file.exists()) else {}
    for entry in sweep.tasks:
        task_dir = out.local / entry.name
        if resume and (task_dir / DONE_FILE).exists() and entry.name in done_rows:
            print(f"[{entry.name}] finished earlier; skipped", flush=True)
            all_rows += done_rows[entry.name]
            continue
        try:
            rows, metric, specs, dataset = run_task(sweep, entry, out, resume, datasets[entry.name])
        except (ConfigError, ValueError, KeyError) as e:
            print(f"error: {entry.name}: {e}", file=sys.stderr)
            return None
        task_dir.mkdir(parents=True, exist_ok=True)
        best = write_best_yaml(
            sweep, entry, rows, specs, dataset, out.local / f"best_{entry.name}.yaml"
        )
        plots = optuna_plots(rows, specs, task_dir, entry.name)
        all_rows += rows
        done_rows[entry.name] = rows
        state_file.write_text(json.dumps(done_rows, default=str))
        (task_dir / DONE_FILE).write_text("done\n")
        # the task's files beside Tune's experiment on the storage, its done-marker last
        out.push_top([f"{entry.name}/{p.name}" for p in plots] + [f"{entry.name}/{DONE_FILE}"])
        if best:
            print(
                f"[{entry.name}] best {best['metric']} {best['score']:.3f} with "
                + ", ".join(f"{k}={best[k]}" for k in specs),
                flush=True,
            )
    return all_rows


def _track_summary(sweep, out: Output) -> None:
    """The sweep's tables and best settings as one more tracked run."""
    summary = sweep.track.start(
        f"{sweep.name}-results",
        {
            "sweep": sweep.name,
            "tasks": [e.name for e in sweep.tasks],
            "num_samples": sweep.num_samples,
            "search": sweep.search,
        },
        out.local,
        group=sweep.name,
        resume=True,
    )
    summary.files(sorted(out.local.glob("results.*")) + sorted(out.local.glob("best_*.yaml")))
    summary.finish()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        sweep = load_sweep(args.sweep)
        sweep.track = sweep.track.override(args.track, args.track_project, args.track_uri)
        sweep.track.check()
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Output.of(args.output or results_location("sweeps", sweep.name))
    if args.dry_run:
        print(describe(sweep, str(find_shipped("configs", args.sweep)), str(out)), end="")
        return 0
    from plcql_ray.data.schema import DatasetError

    try:
        _open_output(out, sweep, args.resume, args.resume_or_start)
        datasets = _sweep_datasets(sweep, args.verify)
    except (ConfigError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    args.resume = args.resume or args.resume_or_start
    out.local.mkdir(parents=True, exist_ok=True)
    print(
        f"sweep {sweep.name!r}: {len(sweep.tasks)} task(s), {sweep.num_samples} trials each; "
        f"outputs: {out.uri or out.local.resolve()}",
        flush=True,
    )

    from plcql_ray import ray_setup

    os.environ.setdefault("RAY_DATA_DISABLE_PROGRESS_BARS", "1")
    per_trial = _trial_cpus(sweep.trial)
    ray_setup.connect(args.address, local_cpus=math.ceil(per_trial * sweep.max_concurrent_trials))

    all_rows = _run_tasks(sweep, out, args.resume, datasets)
    if all_rows is None:
        return 2
    write_tables(all_rows, out.local)
    if sweep.track:
        _track_summary(sweep, out)
    out.push_top()
    where = out.uri or out.local
    print(
        f"results: {where}/results.csv, {where}/results.md; best configs: "
        f"{', '.join(str(p.name) for p in sorted(out.local.glob('best_*.yaml')))}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
