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
import errno
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import yaml

from plcql_ray import runstate
from plcql_ray.behaviour.store import MissingBundleError
from plcql_ray.core.config import (
    VARIANTS,
    ConfigError,
    CoreConfig,
    check_fields,
    field_listing,
    read_yaml_mapping,
)
from plcql_ray.data.schema import DatasetError
from plcql_ray.data.verify import VERIFY_MODES
from plcql_ray.defaults import SPEED_TRAINING, TRAIN_DEFAULTS
from plcql_ray.errors import in_chain, innermost
from plcql_ray.paths import find_shipped, is_sweep, missing_shipped
from plcql_ray.tracking import Tracking, add_track_arguments
from plcql_ray.train_loop import final_line, train_loop, write_outputs
from plcql_ray.train_run import (
    DEFAULT_TASK,
    Stopped,
    build_config,
    install_stop_handlers,
    nonfinite_error,
    prepare_run,
    resolved_training,
    restore,
    start_algorithm,
    start_tracking,
    sync_outputs,
)

DEBUG_ENV = "PLCQL_RAY_DEBUG"
DEFAULT_QUALITY = "medium-replay"
RUN_KEYS = (
    "task",
    "quality",
    "dataset",
    "num_updates",
    "batch_size",
    "num_learners",
    "num_gpus_per_learner",
    "num_cpus_per_learner",
    "eval_every",
    "eval_episodes",
    "eval_workers",
    "seed",
    "checkpoint_every",
    "updates_per_iteration",
    "training",
)
DEFAULTS: dict[str, Any] = {
    # task None: not given; then --dataset's card decides, else DEFAULT_TASK is built
    "task": None,
    "quality": DEFAULT_QUALITY,
    "dataset": None,
    **{k: v for k, v in TRAIN_DEFAULTS.items() if k in RUN_KEYS},
}
# Speed settings of the main job: resolved for the machine at start-up (core/speed/choice.py).
DEFAULT_TRAINING: dict[str, Any] = dict(SPEED_TRAINING)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m plcql_ray.train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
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
    a(
        "--config",
        help="YAML file (or a shipped one's name: mpe_spread) of run keys and a "
        "`training:` mapping of PLCQL fields",
    )
    a(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override one PLCQL field, e.g. --set alpha=2.5 (repeatable)",
    )
    a("--output", help="output directory (default results/<task>-<quality>-<variant>-<time>)")
    a(
        "--resume",
        action="store_true",
        help="continue from the latest checkpoint in --output (refused when there is none)",
    )
    a(
        "--resume-or-start",
        action="store_true",
        help="continue from the latest checkpoint in --output if there is one, else start",
    )
    a(
        "--verify",
        choices=VERIFY_MODES,
        default="full",
        help="check the dataset's shards against its card before training: full (sizes and "
        "SHA-256, default), size (names, sizes, Parquet footers), none (the card only)",
    )
    a(
        "--debug",
        action="store_true",
        help=f"print tracebacks for dataset and input errors (also {DEBUG_ENV}=1)",
    )
    a("--quiet", action="store_true", help="no progress bar")
    a(
        "--max-failures",
        type=int,
        default=3,
        help="restart dead learners from the last checkpoint up to this many times",
    )
    a(
        "--autoscaling",
        action="store_true",
        help="the cluster autoscales: wait for resources it lacks now instead of refusing",
    )
    add_track_arguments(p)
    a(
        "--dry-run",
        action="store_true",
        help="print the fully resolved configuration as YAML and exit (no Ray, no data read "
        "beyond the dataset card, nothing built)",
    )
    a(
        "--fields",
        action="store_true",
        help="print every training field (--set FIELD=VALUE) with its default and meaning "
        "as a Markdown page (docs/configuration.md) and exit",
    )
    return p


def fields_page() -> str:
    """docs/configuration.md: every ``CoreConfig`` field, from its documentation."""
    return (
        "# Training fields\n\n"
        "Generated by `python -m plcql_ray.train --fields` from `CoreConfig`'s field "
        "documentation (`plcql_ray/core/config.py`); do not edit. Each is set with "
        "`--set FIELD=VALUE`, in a `training:` mapping of a configuration, sweep or "
        "experiment file, or as a keyword of `PLCQLConfig.training(...)`; the same "
        "check names an unknown field in all of them.\n\n" + field_listing("markdown") + "\n"
    )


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
        if is_sweep(
            read_yaml_mapping(
                config, f"--config {args.config}", missing_shipped("configs", sweeps=False)
            )
        ):
            raise ConfigError(
                f"--config {config}: a tune sweep (it has tasks:), not a "
                f"training configuration; run it with plcql-tune {args.config}"
            )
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
    track = track.override(
        getattr(args, "track", None),
        getattr(args, "track_project", None),
        getattr(args, "track_uri", None),
    )
    track.check()
    s["track"] = track
    return s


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
        dataset, status = (
            str(path),
            ("cached" if is_complete(path) else "not built yet (a real run builds it first)"),
        )
    run.update(dataset=dataset, dataset_status=status)
    if status != "not built yet (a real run builds it first)":
        cfg = build_config(s, dataset)
        cfg.check()
        card = cfg.dataset_card
        run.update(
            task=card.task,
            quality=card.quality,
            n_agents=card.n_agents,
            transitions=card.transitions,
        )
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
    install_stop_handlers(run)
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
        print(
            f"stopped at update {st.updates}: checkpoint {st.checkpoint}; continue with "
            f"--resume --output {run.remote or run.out}",
            file=sys.stderr,
            flush=True,
        )
        return 128 + st.signum
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EROFS):
            raise
        last = runstate.latest_intact(run.out, warn=lambda m: None)
        print(
            f"error: {run.out}: cannot write ({os.strerror(e.errno)}); the partial "
            f"checkpoint or file was removed; last good checkpoint: "
            f"{last[0] if last else 'none'}",
            file=sys.stderr,
            flush=True,
        )
        return 2
    except Exception as e:
        bad = nonfinite_error(e)
        if bad is None:
            raise
        last = runstate.latest_intact(run.out, warn=lambda m: None)
        print(
            f"error: {bad} (no checkpoint written for it); last good checkpoint: "
            f"{last[0] if last else 'none'}",
            file=sys.stderr,
            flush=True,
        )
        return 3
    finally:
        run.tracked.finish(status)
        run.algo.stop()
    print(
        f"done: {run.done} updates in {result['wall_time_s']:.0f} s; {final_line(result, run.card)}"
    )
    where = run.remote or run.out.resolve()
    print(
        f"outputs: {where}  (result.json, metrics.jsonl/csv, evaluations.jsonl, "
        "curves.png, checkpoints/)"
    )
    if run.can_eval:
        print(
            f"next: python -m plcql_ray.evaluate {where} --episodes 100   "
            f"(add --render {Path(str(where)).name}.gif to watch it; "
            f"python -m plcql_ray.export {where} --format onnx to export it)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
