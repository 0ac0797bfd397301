"""A training run's lifecycle around its loop: settings to an RLlib config, the run's
directory and remote output, the algorithm's start, resume from a checkpoint, tracking,
the stop signals, and recovery of dead learners."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from plcql_ray import runstate, storage
from plcql_ray.core.config import (
    ConfigError,
    CoreConfig,
)
from plcql_ray.data.cache import ensure_dataset
from plcql_ray.data.verify import describe_verification, verify_dataset
from plcql_ray.errors import in_chain
from plcql_ray.paths import results_location
from plcql_ray.tracking import Tracked, Tracking

DEFAULT_TASK = "mpe/spread"
EVALUATIONS = "evaluations.jsonl"  # every evaluation's per-episode returns and lengths
# files rewritten in place (their size may not change): always uploaded by a sync
_REWRITTEN = ("run.json", "result.json", "metrics.csv", "curves.png")
# a Ray actor's death: a learner process that is gone
_ACTOR_DEATH = {
    "RayActorError",
    "ActorDiedError",
    "ActorUnavailableError",
    "ActorUnschedulableError",
}


def build_config(s: dict[str, Any], dataset: str):
    from plcql_ray.algorithm import PLCQLConfig

    cfg = (
        PLCQLConfig()
        .dataset(dataset, task=s["task"])  # a task given with --dataset must match its card
        .training(
            train_batch_size_per_learner=s["batch_size"],
            updates_per_iteration=s["updates_per_iteration"],
            **s["training"],
        )
        .learners(
            num_learners=s["num_learners"],
            num_gpus_per_learner=s["num_gpus_per_learner"],
            num_cpus_per_learner=s["num_cpus_per_learner"],
        )
        .debugging(seed=s["seed"])
        .evaluation_plcql(interval=0, episodes=s["eval_episodes"], workers=s["eval_workers"])
    )
    return cfg


def resolved_training(cfg_or_core, n_agents: int | None = None) -> dict[str, Any]:
    """Every PLCQL field as the run will use it (variant defaults applied)."""
    core = cfg_or_core if isinstance(cfg_or_core, CoreConfig) else cfg_or_core.core_config()
    d = core.to_dict()
    d["ensemble_size"] = core.ensemble
    d["actor_bc"] = core.effective_actor_bc  # the variant's where not set
    d["alpha"] = core.effective_alpha  # 0 where the variant has no penalty
    for k, v in d.items():
        if isinstance(v, tuple):
            d[k] = list(v)
    return d


def save_checkpoint(algo, out: Path, updates: int, keep: int = 3) -> Path:
    return runstate.save_checkpoint(algo, out, updates, keep)


def _speed_line(speed: dict[str, Any]) -> str:
    times = ", ".join(f"{k} {v:.3g}" for k, v in speed.get("measured", {}).items())
    hw = speed.get("hardware", {})
    return (
        f"speed: penalty {speed['penalty_precision']}, "
        f"{'compiled' if speed['compile'] else 'eager'} on {hw.get('name', '?')} "
        f"[{hw.get('capability', '?')}] ({speed['reason']})"
        + (f"; measured (us/transition) {times}" if times else "")
        + f"; set-up {speed.get('setup_s', 0.0):.1f} s"
        + "".join(f"\nwarning: {w}" for w in speed.get("warnings", ()))
    )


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
        raise ConfigError(
            f"--output {remote} exists and is not empty ({len(present)} files; "
            "use --resume to continue)"
        )
    staging = storage.staging_dir(remote)
    if resume and present:
        storage.download_dir(remote, staging)
    elif staging.exists():
        shutil.rmtree(staging)
    return remote


def sync_outputs(run: Run) -> None:
    """Mirror the staging directory to ``--output s3://...`` (no-op for local outputs)."""
    if run.remote is not None:
        storage.sync_up(run.out, run.remote, always=_REWRITTEN)


def prepare_run(s: dict[str, Any], args: argparse.Namespace) -> Run:
    """Settings: the dataset (built on first use), the config, every check, the output
    directory. Raises ConfigError/DatasetError (exit 2) before Ray starts."""
    from plcql_ray.envs import is_registered

    dataset = s.get("dataset") or str(
        ensure_dataset(
            s["task"] or DEFAULT_TASK, s["quality"], seed=s["seed"], progress=not args.quiet
        )
    )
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
        f"{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    )
    storage.Output.of(target).check()
    remote = _remote_output(target, resume)
    # object storage: work in a local staging copy, mirrored up
    out = storage.staging_dir(remote) if remote is not None else storage.Output.of(target).local
    if out.exists() and not resume and any(out.iterdir()):
        raise ConfigError(f"--output {out} exists and is not empty (use --resume to continue)")
    if args.resume and runstate.latest_intact(out, warn=lambda m: None) is None:
        raise ConfigError(
            f"--resume: {remote or out} holds no checkpoint to resume from "
            "(check --output; --resume-or-start starts a fresh run there)"
        )
    ident = runstate.run_identity({**s, "dataset": dataset}, card, resolved_training(cfg))
    changes = runstate.check_resume(out, ident) if resume else []
    if resume and (out / "checkpoints").exists():
        runstate.latest_intact(out, warn=lambda m: None)  # none intact: refuse now, not later
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    runstate.write_identity(out, ident, changes)
    for c in changes:
        print(f"resume: {c} (recorded in {runstate.RUN_FILE})")
    print(
        f"plcql_ray.train: {variant} on {card.task}/{card.quality} "
        f"({card.transitions} transitions, {card.n_agents} agents)"
    )
    print(f"dataset: {dataset}")
    print(
        f"outputs: {remote or out.resolve()}" + (f" (staged in {out})" if remote else ""),
        flush=True,
    )
    run = Run(
        s,
        cfg,
        dataset,
        out,
        remote=remote,
        can_eval=is_registered(card.task),
        autoscaling=bool(getattr(args, "autoscaling", False)),
        max_failures=int(getattr(args, "max_failures", 3)),
        verification=verification.to_dict(),
        created_out=created,
    )
    if not run.can_eval:  # converted external data (e.g. SMAC): no environment to evaluate in
        print(
            f"note: task {card.task!r} has no registered environment; training without evaluation",
            flush=True,
        )
    return run


def start_algorithm(run: Run) -> None:
    """Ray (a cluster if there is one, else a local instance sized for the job) and the
    algorithm, whose learners resolve their speed settings here."""
    from ray.data import DataContext

    from plcql_ray import ray_setup

    s = run.s
    run.mode = ray_setup.connect(
        local_cpus=math.ceil(s["num_learners"] * s["num_cpus_per_learner"]) + s["eval_workers"] + 2
    )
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
    return not (
        msg.startswith("An exception was raised from a task of operator")
        or msg.startswith("Exception occurred in user code")
    )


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
    trim_evaluations(run)
    run.start = run.done


def trim_evaluations(run: Run) -> None:
    """The evaluations up to the checkpoint the run continues from (a fresh run: none)."""
    path = run.out / EVALUATIONS
    keep = (
        [r for r in runstate.read_metrics(path) if r.get("num_updates", 0) <= run.done]
        if run.done
        else []
    )
    path.write_text("".join(json.dumps(r) + "\n" for r in keep))


def config_record(run: Run) -> dict[str, Any]:
    """The run's settings with its resolved PLCQL fields (result.json, tracked params)."""
    return {
        **{k: v for k, v in run.s.items() if k not in ("training", "track")},
        "training": resolved_training(run.cfg),
    }


def tensorboard_writer(out: Path):
    from tensorboardX import SummaryWriter

    return SummaryWriter(str(out / "tb"))


def start_tracking(run: Run, resume: bool) -> None:
    """The run in MLflow / W&B (``--track``): its resolved configuration as parameters
    (a resumed run continues the tracked run it began)."""
    track: Tracking = run.s["track"]
    if track:
        run.tracked = track.start(
            run.out.name,
            config_record(run),
            run.out,
            group=f"{run.card.task}/{run.card.quality}",
            resume=resume,
        )
        if resume and run.done:  # the rows up to the checkpoint, as a fresh run logged them
            for r in run.rows:
                run.tracked.log(r, r["num_updates"])


class Stopped(Exception):
    """SIGTERM / SIGINT (``ray job stop``, Ctrl-C): stopped after a checkpoint."""

    def __init__(self, signum: int, updates: int, checkpoint: Path):
        self.signum, self.updates, self.checkpoint = signum, updates, checkpoint
        super().__init__(f"stopped at update {updates}")


def install_stop_handlers(run: Run) -> None:
    """The first SIGTERM/SIGINT asks the loop to checkpoint and stop at the end of the
    current iteration; a second one stops at once."""
    import signal

    def handler(signum, frame):
        if run.stop_signal is not None:
            raise KeyboardInterrupt
        run.stop_signal = signum
        print(
            f"\nsignal {signal.Signals(signum).name}: stopping after this iteration "
            "(with a checkpoint)",
            file=sys.stderr,
            flush=True,
        )

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)


def nonfinite_error(e: BaseException):
    """The NonFiniteError inside ``e`` (directly, as a cause, or in a Ray task error)."""
    from plcql_ray.core.results import NonFiniteError

    return in_chain(e, lambda x: isinstance(x, NonFiniteError))


def learner_died(e: BaseException) -> bool:
    """Whether ``e`` is (or wraps) a Ray actor's death: a learner process that is gone."""
    return (
        in_chain(e, lambda x: bool({c.__name__ for c in type(x).__mro__} & _ACTOR_DEATH))
        is not None
    )


def recover_learners(run: Run, err: BaseException) -> None:
    """A learner died: rebuild the algorithm (fresh learner actors), restore the newest
    intact checkpoint and drop the metrics rows after it, so the run goes on as if the
    lost updates had never happened (same RNG state, same data order)."""
    print(
        f"\nlearner failure ({type(err).__name__}); restarting the learners from the last "
        f"checkpoint ({run.failures} of at most {run.max_failures})",
        file=sys.stderr,
        flush=True,
    )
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
    trim_evaluations(run)
    print(f"restarted at update {run.done}", file=sys.stderr, flush=True)
