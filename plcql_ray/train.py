"""``python -m plcql_ray.train``: train PLCQL (or a baseline) on an offline dataset.

Runs the same way on a laptop and under ``ray job submit -- python -m plcql_ray.train``:
it connects to a running Ray cluster when there is one (RAY_ADDRESS, or ``ray start``
on this machine) and starts a local one otherwise.

Writes under --output: result.json, metrics.jsonl and metrics.csv (one row per
iteration), evaluations.jsonl (each evaluation's per-episode returns and lengths),
TensorBoard events, checkpoints/ (every --checkpoint-every updates and at the end,
written atomically, each with the policy.json that ``plcql_ray.Policy.load`` reads) and
curves.png (score/return and E[k|s'] against updates, redrawn at every evaluation).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import errno
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import yaml

from plcql_ray import runstate, storage
from plcql_ray.behaviour.store import MissingBundleError
from plcql_ray.core.config import (
    VARIANTS,
    ConfigError,
    CoreConfig,
    check_fields,
    field_listing,
    read_yaml_mapping,
)
from plcql_ray.data.cache import ensure_dataset
from plcql_ray.data.schema import DatasetError
from plcql_ray.data.verify import VERIFY_MODES, describe_verification, verify_dataset
from plcql_ray.defaults import SPEED_TRAINING, TRAIN_DEFAULTS
from plcql_ray.errors import in_chain, innermost
from plcql_ray.paths import find_shipped, is_sweep, missing_shipped, results_location
from plcql_ray.tracking import Tracked, Tracking, add_track_arguments

DEBUG_ENV = "PLCQL_RAY_DEBUG"
DEFAULT_TASK = "mpe/spread"
DEFAULT_QUALITY = "medium-replay"
RUN_KEYS = ("task", "quality", "dataset", "num_updates", "batch_size", "num_learners",
            "num_gpus_per_learner", "num_cpus_per_learner", "eval_every", "eval_episodes",
            "eval_workers", "seed", "checkpoint_every", "updates_per_iteration", "training")
DEFAULTS: dict[str, Any] = {
    # task None: not given; then --dataset's card decides, else DEFAULT_TASK is built
    "task": None, "quality": DEFAULT_QUALITY, "dataset": None,
    **{k: v for k, v in TRAIN_DEFAULTS.items() if k in RUN_KEYS},
}
# Speed settings of the main job: resolved for the machine at start-up (core/speed/choice.py).
DEFAULT_TRAINING: dict[str, Any] = dict(SPEED_TRAINING)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m plcql_ray.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    a = p.add_argument
    a("--task", help=f"task id (default {DEFAULT_TASK})")
    a("--quality", help=f"dataset quality, used with --task (default {DEFAULT_QUALITY})")
    a("--dataset", help="dataset directory or URI (overrides --task/--quality)")
    a("--variant", choices=VARIANTS, help="algorithm variant (default plcql)")
    a("--k", type=int, help="agents replaced per transition (variant fixed-k)")
    a("--num-updates", type=int, help="total PLCQL updates per learner")
    a("--num-learners", type=int, help="0: learn in this process; N >= 1: N Ray learner actors")
    a("--num-gpus-per-learner", type=float, help="GPUs per learner (0: CPU)")
    a("--num-cpus-per-learner", type=float, help="CPUs per learner actor (default 1)")
    a("--batch-size", type=int, help="minibatch size per learner")
    a("--eval-every", type=int, help="evaluate every N updates (0: only at the end)")
    a("--eval-episodes", type=int, help="episodes per evaluation")
    a("--eval-workers", type=int, help="parallel evaluation workers")
    a("--checkpoint-every", type=int, help="checkpoint every N updates")
    a("--updates-per-iteration", type=int, help="updates per algo.train() call")
    a("--seed", type=int)
    a("--config", help="YAML file (or a shipped one's name: mpe_spread) of run keys and a "
                       "`training:` mapping of PLCQL fields")
    a("--set", action="append", default=[], metavar="FIELD=VALUE",
      help="override one PLCQL field, e.g. --set alpha=2.5 (repeatable)")
    a("--output", help="output directory (default results/<task>-<quality>-<variant>-<time>)")
    a("--resume", action="store_true",
      help="continue from the latest checkpoint in --output (refused when there is none)")
    a("--resume-or-start", action="store_true",
      help="continue from the latest checkpoint in --output if there is one, else start")
    a("--verify", choices=VERIFY_MODES, default="full",
      help="check the dataset's shards against its card before training: full (sizes and "
           "SHA-256, default), size (names, sizes, Parquet footers), none (the card only)")
    a("--debug", action="store_true",
      help=f"print tracebacks for dataset and input errors (also {DEBUG_ENV}=1)")
    a("--quiet", action="store_true", help="no progress bar")
    a("--max-failures", type=int, default=3,
      help="restart dead learners from the last checkpoint up to this many times")
    a("--autoscaling", action="store_true",
      help="the cluster autoscales: wait for resources it lacks now instead of refusing")
    add_track_arguments(p)
    a("--dry-run", action="store_true",
      help="print the fully resolved configuration as YAML and exit (no Ray, no data read "
           "beyond the dataset card, nothing built)")
    a("--fields", action="store_true",
      help="print every training field (--set FIELD=VALUE) with its default and meaning "
           "as a Markdown page (docs/configuration.md) and exit")
    return p


def fields_page() -> str:
    """docs/configuration.md: every ``CoreConfig`` field, from its documentation."""
    return ("# Training fields\n\n"
            "Generated by `python -m plcql_ray.train --fields` from `CoreConfig`'s field "
            "documentation (`plcql_ray/core/config.py`); do not edit. Each is set with "
            "`--set FIELD=VALUE`, in a `training:` mapping of a configuration, sweep or "
            "experiment file, or as a keyword of `PLCQLConfig.training(...)`; the same "
            "check names an unknown field in all of them.\n\n"
            + field_listing("markdown") + "\n")


def _parse_value(v: str) -> Any:
    """YAML, plus the numbers YAML 1.1 leaves as strings (``1e-3``, ``1e39``)."""
    x = yaml.safe_load(v)
    if isinstance(x, str):
        try:
            return float(x)
        except ValueError:
            return x
    return x


def resolve_settings(args: argparse.Namespace) -> dict[str, Any]:
    """Defaults <- YAML --config <- command-line flags. Validates names up front."""
    s = dict(DEFAULTS)
    training: dict[str, Any] = dict(DEFAULT_TRAINING)
    track = Tracking()
    if args.config:
        try:
            config = find_shipped("configs", args.config)
        except ValueError as e:
            raise ConfigError(f"--config {e}") from None
        if is_sweep(read_yaml_mapping(config, f"--config {args.config}",
                                      missing_shipped("configs", sweeps=False))):
            raise ConfigError(f"--config {config}: a tune sweep (it has tasks:), not a "
                              f"training configuration; run it with plcql-tune {args.config}")
        y = read_yaml_mapping(config, f"--config {args.config}", known=[*RUN_KEYS, "track"])
        training.update(y.pop("training", None) or {})
        track = Tracking.of(y.pop("track", None), f"--config {args.config}: track")
        s.update(y)
    for key in RUN_KEYS:
        v = getattr(args, key, None)
        if v is not None:
            s[key] = v
    if args.variant is not None:
        training["variant"] = args.variant
    if args.k is not None:
        training["k"] = args.k
    for item in args.set:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected FIELD=VALUE")
        k, v = item.split("=", 1)
        training[k.strip()] = _parse_value(v)
    check_fields(training, "training (--set, --config)")
    s["training"] = training
    track = track.override(getattr(args, "track", None), getattr(args, "track_project", None),
                           getattr(args, "track_uri", None))
    track.check()
    s["track"] = track
    return s


def build_config(s: dict[str, Any], dataset: str):
    from plcql_ray.algorithm import PLCQLConfig

    cfg = (
        PLCQLConfig()
        .dataset(dataset, task=s["task"])  # a task given with --dataset must match its card
        .training(train_batch_size_per_learner=s["batch_size"],
                  updates_per_iteration=s["updates_per_iteration"], **s["training"])
        .learners(num_learners=s["num_learners"],
                  num_gpus_per_learner=s["num_gpus_per_learner"],
                  num_cpus_per_learner=s["num_cpus_per_learner"])
        .debugging(seed=s["seed"])
        .evaluation_plcql(interval=0, episodes=s["eval_episodes"], workers=s["eval_workers"])
    )
    return cfg


def resolved_training(cfg_or_core, n_agents: int | None = None) -> dict[str, Any]:
    """Every PLCQL field as the run will use it (variant defaults applied)."""
    core = cfg_or_core if isinstance(cfg_or_core, CoreConfig) else cfg_or_core.core_config()
    d = core.to_dict()
    d["ensemble_size"] = core.ensemble
    d["actor_bc"] = core.bc_weight  # the variant's where not set
    d["alpha"] = core.penalty_weight  # 0 where the variant has no penalty
    for k, v in d.items():
        if isinstance(v, tuple):
            d[k] = list(v)
    return d


def dry_run(s: dict[str, Any]) -> dict[str, Any]:
    """The resolved run: run keys and every PLCQL field. Reads at most the dataset card;
    a default dataset that is not cached yet is named, not built."""
    from plcql_ray.data.cache import cached_path, is_complete
    from plcql_ray.envs.registry import task_training_defaults

    run = {k: v for k, v in s.items() if k not in ("training", "track")}
    run["track"] = s["track"].to_dict()
    dataset = s.get("dataset")
    status = "given"
    if not dataset:
        path = cached_path(s["task"] or DEFAULT_TASK, s["quality"], "small", s["seed"])
        dataset, status = str(path), ("cached" if is_complete(path) else "not built yet "
                                      "(a real run builds it first)")
    run.update(dataset=dataset, dataset_status=status)
    if status != "not built yet (a real run builds it first)":
        cfg = build_config(s, dataset)
        cfg.check()
        card = cfg.dataset_card
        run.update(task=card.task, quality=card.quality, n_agents=card.n_agents,
                   transitions=card.transitions)
        training = resolved_training(cfg)
    else:
        task = s["task"] or DEFAULT_TASK
        run["task"] = task
        kw = dict(s["training"])
        for k, v in task_training_defaults(task).items():
            if kw.get(k) is None:
                kw[k] = v
        core = CoreConfig.from_dict(kw)
        core.validate()
        training = resolved_training(core)
    return {"run": run, "training": training}


def _save_checkpoint(algo, out: Path, updates: int, keep: int = 3) -> Path:
    return runstate.save_checkpoint(algo, out, updates, keep)


def _flat_metrics(result: dict[str, Any]) -> dict[str, float]:
    """The learner's metrics. Evaluations are added by the caller only on the rows where
    one ran (the algorithm's result repeats the latest one, for Tune)."""
    out = {}
    learner = result.get("learners", {}).get("default_policy", {})
    for k, v in learner.items():
        if isinstance(v, int | float) and not isinstance(v, bool):
            out[k] = float(v)
    return out


def _speed_line(speed: dict[str, Any]) -> str:
    times = ", ".join(f"{k} {v:.3g}" for k, v in speed.get("measured", {}).items())
    hw = speed.get("hardware", {})
    return (f"speed: penalty {speed['penalty_precision']}, "
            f"{'compiled' if speed['compile'] else 'eager'} on {hw.get('name', '?')} "
            f"[{hw.get('capability', '?')}] ({speed['reason']})"
            + (f"; measured (us/transition) {times}" if times else "")
            + f"; set-up {speed.get('setup_s', 0.0):.1f} s"
            + "".join(f"\nwarning: {w}" for w in speed.get("warnings", ())))


def plot_curves(rows: list[dict[str, float]], path: Path, has_score: bool,
                dataset_return: float | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    ev = [r for r in rows if "eval/return_mean" in r]
    key = "eval/score_mean" if has_score else "eval/return_mean"
    if ev:
        xs = [r["num_updates"] for r in ev]
        ys = [r[key] for r in ev]
        ax1.plot(xs, ys, marker="o", label="decentralised actors")
    if dataset_return is not None and not has_score:
        ax1.axhline(dataset_return, color="grey", ls="--", label="dataset mean return")
        ax1.legend(loc="best", fontsize=8)
    ax1.set_xlabel("updates")
    ax1.set_ylabel("normalised score" if has_score else "episode return")
    ax1.set_title("evaluation (latest, not best)")
    won = [r for r in ev if r.get("eval/win_rate") is not None]
    if won:  # SMAX: the win rate with its 95% Wilson interval, on its own axis
        ax3 = ax1.twinx()
        p = [r["eval/win_rate"] for r in won]
        ci = [r.get("eval/win_ci") or (w, w) for r, w in zip(won, p)]
        ax3.errorbar([r["num_updates"] for r in won], p,
                     yerr=[[w - c[0] for w, c in zip(p, ci)], [c[1] - w for w, c in zip(p, ci)]],
                     color="tab:red", marker="s", capsize=3, label="win rate (95% CI)")
        ax3.set_ylim(0, 1)
        ax3.set_ylabel("win rate", color="tab:red")
        ax3.legend(loc="lower right", fontsize=8)
    kk = [r for r in rows if "par/expected_k" in r]
    if kk:
        ax2.plot([r["num_updates"] for r in kk], [r["par/expected_k"] for r in kk])
    ax2.set_xlabel("updates")
    ax2.set_ylabel("E[k | s']")
    ax2.set_title("agents replaced in the target")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@dataclass
class Run:
    """One training run's state, passed through the steps of ``main``."""

    s: dict[str, Any]  # resolved settings (run keys and `training`)
    cfg: Any  # PLCQLConfig
    dataset: str
    out: Path
    can_eval: bool
    algo: Any = None
    mode: str = ""  # how Ray was reached: "local", "cluster" or "existing"
    setup_s: float = 0.0  # building the algorithm, speed set-up and compilation included
    speed: dict[str, Any] = field(default_factory=dict)
    rows: list[dict[str, float]] = field(default_factory=list)
    remote: str | None = None  # --output on object storage (out is its local staging copy)
    verification: dict[str, Any] = field(default_factory=dict)  # what verify_dataset checked
    debug: bool = False  # --debug / PLCQL_RAY_DEBUG: tracebacks, Ray Data's error logs
    created_out: bool = False  # this run made the output directory (removed if it fails
    # before its first update, so a corrected rerun needs no --resume)
    autoscaling: bool = False  # wait for resources instead of refusing
    max_failures: int = 3  # learner restarts from the last checkpoint before giving up
    failures: int = 0
    stop_signal: int | None = None  # SIGTERM/SIGINT received: checkpoint and stop
    done: int = 0  # updates so far
    start: int = 0  # updates at the start of this process (after a resume)
    train_time: float = 0.0
    t_start: float = field(default_factory=time.time)
    tracked: Tracked = field(default_factory=Tracked)  # MLflow / W&B runs (--track)

    @property
    def card(self):
        return self.cfg.dataset_card

    @property
    def metrics_path(self) -> Path:
        return self.out / "metrics.jsonl"


def _remote_output(output: str | None, resume: bool) -> str | None:
    """``--output s3://...``: check the bucket, refuse a used prefix unless resuming, and
    set up the local staging directory (a fresh download of the prefix on --resume)."""
    if not storage.is_uri(output):
        return None
    remote = str(output).rstrip("/")
    storage.require_bucket(remote)
    present = storage.listing(remote)
    if present and not resume:
        raise ConfigError(f"--output {remote} exists and is not empty ({len(present)} files; "
                          "use --resume to continue)")
    staging = storage.staging_dir(remote)
    if resume and present:
        storage.download_dir(remote, staging)
    elif staging.exists():
        shutil.rmtree(staging)
    return remote


# files rewritten in place (their size may not change): always uploaded by a sync
_REWRITTEN = ("run.json", "result.json", "metrics.csv", "curves.png")


def sync_outputs(run: Run) -> None:
    """Mirror the staging directory to ``--output s3://...`` (no-op for local outputs)."""
    if run.remote is not None:
        storage.sync_up(run.out, run.remote, always=_REWRITTEN)


def prepare_run(s: dict[str, Any], args: argparse.Namespace) -> Run:
    """Settings: the dataset (built on first use), the config, every check, the output
    directory. Raises ConfigError/DatasetError (exit 2) before Ray starts."""
    from plcql_ray.envs import is_registered

    dataset = s.get("dataset") or str(ensure_dataset(
        s["task"] or DEFAULT_TASK, s["quality"], seed=s["seed"], progress=not args.quiet))
    cfg = build_config(s, dataset)
    cfg.check()
    card = cfg.dataset_card
    verification = verify_dataset(dataset, args.verify, card)
    print(f"dataset verified: {describe_verification(verification)}", flush=True)
    s["task"], s["quality"] = card.task, card.quality  # the data decides, whatever the flags
    variant = cfg.core_config().variant
    resume = args.resume or args.resume_or_start
    target = args.output or results_location(
        f"{card.task.replace('/', '-')}-{card.quality}-{variant}-"
        f"{datetime.now().strftime('%Y%m%d-%H%M%S')}")
    storage.Output.of(target).check()
    remote = _remote_output(target, resume)
    # object storage: work in a local staging copy, mirrored up
    out = storage.staging_dir(remote) if remote is not None else storage.Output.of(target).local
    if out.exists() and not resume and any(out.iterdir()):
        raise ConfigError(f"--output {out} exists and is not empty (use --resume to continue)")
    if args.resume and runstate.latest_intact(out, warn=lambda m: None) is None:
        raise ConfigError(f"--resume: {remote or out} holds no checkpoint to resume from "
                          "(check --output; --resume-or-start starts a fresh run there)")
    ident = runstate.run_identity({**s, "dataset": dataset}, card, resolved_training(cfg))
    changes = runstate.check_resume(out, ident) if resume else []
    if resume and (out / "checkpoints").exists():
        runstate.latest_intact(out, warn=lambda m: None)  # none intact: refuse now, not later
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    runstate.write_identity(out, ident, changes)
    for c in changes:
        print(f"resume: {c} (recorded in {runstate.RUN_FILE})")
    print(f"plcql_ray.train: {variant} on {card.task}/{card.quality} "
          f"({card.transitions} transitions, {card.n_agents} agents)")
    print(f"dataset: {dataset}")
    print(f"outputs: {remote or out.resolve()}"
          + (f" (staged in {out})" if remote else ""), flush=True)
    run = Run(s, cfg, dataset, out, remote=remote, can_eval=is_registered(card.task),
              autoscaling=bool(getattr(args, "autoscaling", False)),
              max_failures=int(getattr(args, "max_failures", 3)),
              verification=verification.to_dict(), created_out=created)
    if not run.can_eval:  # converted external data (e.g. SMAC): no environment to evaluate in
        print(f"note: task {card.task!r} has no registered environment; training without "
              "evaluation", flush=True)
    return run


def start_algorithm(run: Run) -> None:
    """Ray (a cluster if there is one, else a local instance sized for the job) and the
    algorithm, whose learners resolve their speed settings here."""
    from ray.data import DataContext

    from plcql_ray import ray_setup

    s = run.s
    run.mode = ray_setup.connect(local_cpus=math.ceil(
        s["num_learners"] * s["num_cpus_per_learner"]) + s["eval_workers"] + 2)
    import ray

    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    try:
        runstate.check_resources(s, nodes)
    except ConfigError as e:
        if not run.autoscaling:
            raise
        print(f"waiting for the autoscaler: {e}", flush=True)
    ctx = DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.print_on_execution_start = False
    if not run.debug:  # a dataset error is said once, as one line, by main()
        import logging

        for name in ("ray.data", "ray"):  # handler filters see the child loggers' records
            for h in logging.getLogger(name).handlers:
                h.addFilter(_quiet_data_task_errors)
    t0 = time.time()
    run.algo = run.cfg.build_algo()
    run.setup_s = time.time() - t0
    run.speed = run.algo.speed_settings()
    print(_speed_line(run.speed), flush=True)


def _quiet_data_task_errors(record) -> bool:
    """Drops Ray Data's two log lines announcing a failed task (main() reports the
    dataset error they stand for in one line, or re-raises what is not one)."""
    msg = str(record.msg)
    return not (msg.startswith("An exception was raised from a task of operator")
                or msg.startswith("Exception occurred in user code"))


def restore(run: Run, resume: bool) -> None:
    """Continue from the latest complete checkpoint (``--resume``), keeping the metrics
    rows up to it; start the metrics file afresh otherwise."""
    if resume:
        found = runstate.latest_intact(run.out)
        ck = None if found is None else found[0]
        if ck is not None:
            run.algo.restore_from_path(str(ck.resolve()))
            run.done = found[1]
            rows = runstate.read_metrics(run.metrics_path)
            run.rows = [r for r in rows if r.get("num_updates", 0) <= run.done]
            print(f"resumed from {ck} at update {run.done}")
        else:
            print("no checkpoint to resume from; starting fresh")
    run.metrics_path.write_text("".join(json.dumps(r) + "\n" for r in run.rows))
    _trim_evaluations(run)
    run.start = run.done


def _tensorboard(out: Path):
    from tensorboardX import SummaryWriter

    return SummaryWriter(str(out / "tb"))


def start_tracking(run: Run, resume: bool) -> None:
    """The run in MLflow / W&B (``--track``): its resolved configuration as parameters
    (a resumed run continues the tracked run it began)."""
    track: Tracking = run.s["track"]
    if track:
        run.tracked = track.start(run.out.name, _config_record(run), run.out,
                                  group=f"{run.card.task}/{run.card.quality}", resume=resume)
        if resume and run.done:  # the rows up to the checkpoint, as a fresh run logged them
            for r in run.rows:
                run.tracked.log(r, r["num_updates"])


class Stopped(Exception):
    """SIGTERM / SIGINT (``ray job stop``, Ctrl-C): stopped after a checkpoint."""

    def __init__(self, signum: int, updates: int, checkpoint: Path):
        self.signum, self.updates, self.checkpoint = signum, updates, checkpoint
        super().__init__(f"stopped at update {updates}")


def _install_stop_handlers(run: Run) -> None:
    """The first SIGTERM/SIGINT asks the loop to checkpoint and stop at the end of the
    current iteration; a second one stops at once."""
    import signal

    def handler(signum, frame):
        if run.stop_signal is not None:
            raise KeyboardInterrupt
        run.stop_signal = signum
        print(f"\nsignal {signal.Signals(signum).name}: stopping after this iteration "
              "(with a checkpoint)", file=sys.stderr, flush=True)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)


def _nonfinite(e: BaseException):
    """The NonFiniteError inside ``e`` (directly, as a cause, or in a Ray task error)."""
    from plcql_ray.core.results import NonFiniteError

    return in_chain(e, lambda x: isinstance(x, NonFiniteError))


_ACTOR_DEATH = {"RayActorError", "ActorDiedError", "ActorUnavailableError",
                "ActorUnschedulableError"}


def _learner_died(e: BaseException) -> bool:
    """Whether ``e`` is (or wraps) a Ray actor's death: a learner process that is gone."""
    return in_chain(e, lambda x: bool({c.__name__ for c in type(x).__mro__}
                                       & _ACTOR_DEATH)) is not None


def recover_learners(run: Run, err: BaseException) -> None:
    """A learner died: rebuild the algorithm (fresh learner actors), restore the newest
    intact checkpoint and drop the metrics rows after it, so the run goes on as if the
    lost updates had never happened (same RNG state, same data order)."""
    print(f"\nlearner failure ({type(err).__name__}); restarting the learners from the last "
          f"checkpoint ({run.failures} of at most {run.max_failures})", file=sys.stderr,
          flush=True)
    with contextlib.suppress(Exception):  # the dead actor's group may not stop cleanly
        run.algo.stop()
    run.algo = run.cfg.build_algo()
    found = runstate.latest_intact(run.out)
    if found is not None:
        run.algo.restore_from_path(str(found[0].resolve()))
        run.done = found[1]
    else:  # no checkpoint yet: from the start, as a fresh run would
        run.done = 0
    run.rows = [r for r in run.rows if r.get("num_updates", 0) <= run.done]
    run.metrics_path.write_text("".join(json.dumps(r) + "\n" for r in run.rows))
    _trim_evaluations(run)
    print(f"restarted at update {run.done}", file=sys.stderr, flush=True)


def train_loop(run: Run, quiet: bool = False) -> None:
    """Iterations until ``num_updates``: evaluation, metrics (JSONL, TensorBoard), the
    progress line, and checkpoints."""
    from tqdm.auto import tqdm

    s, algo = run.s, run.algo
    total, per_iter = s["num_updates"], s["updates_per_iteration"]
    eval_every = s["eval_every"] or total
    ck_every = s["checkpoint_every"] or total
    run.t_start = time.time()
    last_score = "-"
    writer = _tensorboard(run.out)
    bar = tqdm(total=total, initial=run.done, unit="upd", disable=quiet, dynamic_ncols=True)
    try:
        while run.done < total:
            n = min(per_iter, total - run.done)
            algo.updates_next_iteration = n
            t0 = time.time()
            try:
                result = algo.train()
            except Exception as e:
                if not _learner_died(e) or run.failures >= run.max_failures:
                    raise
                run.failures += 1
                recover_learners(run, e)
                algo = run.algo
                bar.n = run.done
                bar.refresh()
                continue
            run.train_time += time.time() - t0
            run.done += n
            row = {"num_updates": run.done, **_flat_metrics(result)}
            if run.can_eval and (run.done % eval_every == 0 or run.done >= total):
                t_eval = time.time()
                ev = algo.evaluate_actors()
                row["time/eval_s"] = time.time() - t_eval
                row.update({f"eval/{k}": v for k, v in ev.summary().items()})
                _keep_evaluation(run, ev)
                last_score = (f"{ev.score_mean:.1f}" if ev.score_mean is not None
                              else f"R={ev.return_mean:.1f}")
            row["time/wall_s"] = time.time() - run.t_start
            run.rows.append(row)
            with run.metrics_path.open("a") as f:
                f.write(json.dumps(row) + "\n")
            for k, v in row.items():
                if isinstance(v, float) and math.isfinite(v):
                    writer.add_scalar(k, v, run.done)
            run.tracked.log(row, run.done)
            bar.update(n)
            bar.set_postfix_str(
                f"{row.get('perf/updates_per_s', float('nan')):.1f} upd/s "
                f"td {row.get('losses/critic_td', float('nan')):.3g} "
                f"pen {row.get('losses/penalty', float('nan')):.3g} "
                f"k {row.get('par/mean_k', float('nan')):.2f} score {last_score}")
            if "eval/return_mean" in row:  # the curves so far, at every evaluation
                plot_curves(run.rows, run.out / "curves.png",
                            run.card.normalised_score(0.0) is not None,
                            run.card.returns.get("mean"))
            if run.done % ck_every == 0 or run.done >= total or run.stop_signal:
                ck = _save_checkpoint(algo, run.out, run.done)
                sync_outputs(run)
            if run.stop_signal:
                raise Stopped(run.stop_signal, run.done, ck)
    finally:
        bar.close()
        writer.close()


EVALUATIONS = "evaluations.jsonl"  # every evaluation's per-episode returns and lengths


def _trim_evaluations(run: Run) -> None:
    """The evaluations up to the checkpoint the run continues from (a fresh run: none)."""
    path = run.out / EVALUATIONS
    keep = [r for r in runstate.read_metrics(path) if r.get("num_updates", 0) <= run.done] \
        if run.done else []
    path.write_text("".join(json.dumps(r) + "\n" for r in keep))


def _keep_evaluation(run: Run, ev) -> None:
    """One line per evaluation: its update, seed and workers, and each episode's return,
    length (and win flag), so any figure can be recomputed and ``evaluate`` checked."""
    rec = {"num_updates": run.done, **ev.to_dict()}
    with (run.out / EVALUATIONS).open("a") as f:
        f.write(json.dumps(rec) + "\n")


def write_outputs(run: Run) -> dict[str, Any]:
    """metrics.csv, curves.png and result.json (atomically); returns the result."""
    card, rows, done = run.card, run.rows, run.done
    final = next((r for r in reversed(rows) if "eval/return_mean" in r), {})
    keys = sorted({k for r in rows for k in r})
    with (run.out / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    plot_curves(rows, run.out / "curves.png", card.normalised_score(0.0) is not None,
                card.returns.get("mean"))
    result = {
        "task": card.task, "quality": card.quality, "variant": run.cfg.core_config().variant,
        "dataset": run.dataset, "dataset_return_mean": card.returns.get("mean"),
        "dataset_score": card.normalised_score(card.returns["mean"]) if card.returns else None,
        "reference_returns": card.reference_returns,
        "final_evaluation": "evaluation after the last update (not the best one)",
        "score_mean": final.get("eval/score_mean"), "score_std": final.get("eval/score_std"),
        "return_mean": final.get("eval/return_mean"), "return_std": final.get("eval/return_std"),
        "eval_episodes": final.get("eval/episodes"),
        # tasks with a win flag (SMAX): the fraction of evaluation episodes won, 95% CI
        "win_rate": final.get("eval/win_rate"), "win_ci": final.get("eval/win_ci"),
        "updates": done, "num_learners": run.s["num_learners"],
        "learner_nodes": run.algo.learner_nodes,
        "wall_time_s": time.time() - run.t_start, "train_time_s": run.train_time,
        "updates_per_s": ((done - run.start) / run.train_time) if run.train_time else None,
        "setup_s": run.setup_s,
        "dataset_verification": run.verification,
        "speed": run.speed,
        "ray": run.mode,
        "config": _config_record(run),
    }
    tmp = run.out / "result.json.tmp"
    try:
        tmp.write_text(json.dumps(result, indent=2, default=str) + "\n")
    except OSError:
        tmp.unlink(missing_ok=True)  # never a partial result.json (or its temporary)
        raise
    os.replace(tmp, run.out / "result.json")
    return result


def _config_record(run: Run) -> dict[str, Any]:
    """The run's settings with its resolved PLCQL fields (result.json, tracked params)."""
    return {**{k: v for k, v in run.s.items() if k not in ("training", "track")},
            "training": resolved_training(run.cfg)}


def _final_line(result: dict[str, Any], card) -> str:
    if result["return_mean"] is None:
        return "not evaluated (no registered environment)"
    score = (f"normalised score {result['score_mean']:.1f} ± {result['score_std']:.1f}"
             if result["score_mean"] is not None
             else "normalised score n/a (no reference returns)")
    wins = "" if result.get("win_rate") is None else (
        f"; win rate {result['win_rate']:.2f} (95% CI {result['win_ci'][0]:.2f}-"
        f"{result['win_ci'][1]:.2f})")
    return (f"final return {result['return_mean']:.2f} ± {result['return_std']:.2f} "
            f"(dataset mean {card.returns.get('mean'):.2f}); {score}{wins}")


def main(argv: list[str] | None = None) -> int:
    """The run's steps, as they read: settings, Ray and the algorithm, resume, the
    training loop (logging and checkpoints), outputs."""
    args = build_parser().parse_args(argv)
    if args.fields:
        print(fields_page(), end="")
        return 0
    debug = args.debug or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    try:
        s = resolve_settings(args)
        if args.dry_run:
            print(yaml.safe_dump(dry_run(s), sort_keys=False, default_flow_style=None), end="")
            return 0
        run = prepare_run(s, args)
        run.debug = debug
    except (ConfigError, DatasetError, MissingBundleError) as e:  # the user's input: one line
        if debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        start_algorithm(run)
    except Exception as e:
        # resources the cluster cannot give, or the data failing its row checks or its read
        # while the learners load it: one line (the dataset's, not a traceback), nothing ran
        bad = innermost(e, DatasetError) or in_chain(e, lambda x: isinstance(x, ConfigError))
        if bad is None or debug:
            raise
        print(f"error: {bad.args[0] if bad.args else bad}", file=sys.stderr)
        if run.algo is not None:
            with contextlib.suppress(Exception):
                run.algo.stop()
        if run.created_out and run.remote is None:
            shutil.rmtree(run.out, ignore_errors=True)
        return 2
    _install_stop_handlers(run)
    status = "FAILED"
    try:
        restore(run, args.resume or args.resume_or_start)
        start_tracking(run, args.resume or args.resume_or_start)
        train_loop(run, quiet=args.quiet)
        result = write_outputs(run)
        run.tracked.files([run.out / f for f in ("curves.png", "result.json", "metrics.csv")])
        status = "FINISHED"
        sync_outputs(run)
    except Stopped as st:
        status = "KILLED"
        print(f"stopped at update {st.updates}: checkpoint {st.checkpoint}; continue with "
              f"--resume --output {run.remote or run.out}", file=sys.stderr, flush=True)
        return 128 + st.signum
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EROFS):
            raise
        last = runstate.latest_intact(run.out, warn=lambda m: None)
        print(f"error: {run.out}: cannot write ({os.strerror(e.errno)}); the partial "
              f"checkpoint or file was removed; last good checkpoint: "
              f"{last[0] if last else 'none'}",
              file=sys.stderr, flush=True)
        return 2
    except Exception as e:
        bad = _nonfinite(e)
        if bad is None:
            raise
        last = runstate.latest_intact(run.out, warn=lambda m: None)
        print(f"error: {bad} (no checkpoint written for it); last good checkpoint: "
              f"{last[0] if last else 'none'}", file=sys.stderr, flush=True)
        return 3
    finally:
        run.tracked.finish(status)
        run.algo.stop()
    print(f"done: {run.done} updates in {result['wall_time_s']:.0f} s; "
          f"{_final_line(result, run.card)}")
    where = run.remote or run.out.resolve()
    print(f"outputs: {where}  (result.json, metrics.jsonl/csv, evaluations.jsonl, "
          "curves.png, checkpoints/)")
    if run.can_eval:
        print(f"next: python -m plcql_ray.evaluate {where} --episodes 100   "
              f"(add --render {Path(str(where)).name}.gif to watch it; "
              f"python -m plcql_ray.export {where} --format onnx to export it)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
