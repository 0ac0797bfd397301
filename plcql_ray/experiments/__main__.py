"""``python -m plcql_ray.experiments``: run an experiment grid, or report on one.

    python -m plcql_ray.experiments run experiments/paper/ablation_spread.yaml [--output DIR]
        [--address auto] [--resume] [--only KEY=VALUE] [--adopt TRIALS_JSONL]
    python -m plcql_ray.experiments report DIR

``run`` trains every cell of the file as a Ray Tune trial of the RLlib PLCQL algorithm
(as many at once as the cluster's resources allow, each checkpointed and retried from
its checkpoint on failure) and then writes the report; ``--resume`` continues an
interrupted grid without rerunning finished trials; ``--adopt`` takes the finished
trials another output's report recorded (``trials.jsonl``, published beside the report)
so that a grid can go on on another machine. ``report`` (re)writes ``results.md``,
``results.csv``, ``trials.jsonl`` and the curves from what the trials recorded.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from plcql_ray.core.config import ConfigError
from plcql_ray.data.schema import DatasetError
from plcql_ray.data.verify import VERIFY_MODES
from plcql_ray.storage import Output
from plcql_ray.tracking import add_track_arguments


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m plcql_ray.experiments",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run (or --resume) an experiment grid, then report")
    r.add_argument(
        "file",
        help="experiment YAML (experiments/smoke.yaml) or a shipped "
        "experiment's name (smoke, paper/ablation_spread)",
    )
    r.add_argument("--output", help="directory or URI (default results/experiments/<name>)")
    r.add_argument("--address", help="Ray cluster address (default: running cluster or local)")
    r.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted grid (refused when --output holds none)",
    )
    r.add_argument(
        "--resume-or-start",
        action="store_true",
        help="continue the grid in --output if there is one, else start it",
    )
    r.add_argument(
        "--verify",
        choices=VERIFY_MODES,
        default="full",
        help="check each dataset against its card once before any trial: full "
        "(SHA-256 and every row's values), size (sizes, footers, rows), "
        "none",
    )
    r.add_argument(
        "--max-concurrent",
        type=int,
        help="at most this many trials at once (default: as many as fit)",
    )
    r.add_argument("--dry-run", action="store_true", help="list the cells and exit")
    r.add_argument(
        "--only",
        metavar="KEY=VALUE[,...]",
        help="run only the cells that match, e.g. task=mpe/tag-omar,variant=bc|plcql "
        "(keys: task, quality, variant, seed; | separates alternatives); with "
        "--resume into a grid's output, the cells it names that have not run "
        "join that grid and its report",
    )
    r.add_argument(
        "--adopt",
        metavar="TRIALS_JSONL",
        help="take the finished trials a report recorded (its trials.jsonl, e.g. "
        "a published docs/results/<purpose>/<name>/trials.jsonl) into this "
        "grid instead of running them again: same cells and settings, and "
        "the same dataset values, checked before anything runs",
    )
    r.add_argument(
        "--plan",
        action="store_true",
        help="print every trial with its estimated CPU-hours, measured on this "
        "machine (a few updates and episodes per distinct learner), and exit",
    )
    r.add_argument(
        "--protocol",
        help="run (or --plan) the grid under this protocol instead "
        "of the file's (small, paper); the output gets the protocol's suffix",
    )
    add_track_arguments(r)
    r.add_argument(
        "--plan-device", default="cpu", help="device the plan measures updates on (cuda: GPU-hours)"
    )
    rep = sub.add_parser("report", help="write results.md/results.csv/curves for DIR")
    rep.add_argument("dir")
    rep.add_argument(
        "--publish",
        metavar="DOCS_DIR",
        help="also copy the report and its pictures to DOCS_DIR/<name>.md "
        "(e.g. docs/results), links rewritten",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    from plcql_ray.experiments.report import write_report

    if args.cmd == "report":
        return _report(args)

    from plcql_ray.experiments.runner import run_experiment
    from plcql_ray.experiments.spec import load_experiment, select_cells
    from plcql_ray.paths import results_location

    try:
        whole = load_experiment(args.file, args.protocol)
        if args.protocol:  # another budget is another grid: its own output directory
            whole = replace(whole, name=f"{whole.name}-{args.protocol}")
        exp = select_cells(whole, args.only)
        exp = replace(exp, track=exp.track.override(args.track, args.track_project, args.track_uri))
        exp.track.check()
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(exp.describe() + (f"; --only {args.only}" if args.only else ""), flush=True)
    if args.adopt and (args.plan or args.dry_run):  # what would run: the rest
        from plcql_ray.experiments.runner import adopt_records

        try:
            kept = {r.cell.name for r in adopt_records(args.adopt, exp, whole.cells, set())}
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        exp = replace(exp, cells=[c for c in exp.cells if c.name not in kept])
        print(
            f"--adopt {args.adopt}: {len(kept)} finished trials kept; {len(exp.cells)} to run",
            flush=True,
        )
        if not exp.cells:
            return 0
    if args.plan:
        print(_plan(exp, args))
        return 0
    if args.dry_run:
        for c in exp.cells:
            t = c.trial
            print(
                f"  {c.name}: {t['num_updates']} updates, {t['eval_episodes']} episodes "
                f"every {t['eval_every']}, batch {t['batch_size']}"
            )
        return 0
    out = Output.of(args.output or results_location("experiments", exp.name))
    try:
        run_experiment(
            exp,
            out,
            address=args.address,
            resume=args.resume,
            max_concurrent=args.max_concurrent,
            resume_or_start=args.resume_or_start,
            verify=args.verify,
            only=args.only,
            file_cells=whole.cells,
            adopt=args.adopt,
        )
    except (ConfigError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from plcql_ray.experiments.report import failed_trials

    md = write_report(out.local, shown=out.uri)
    failed = failed_trials(out.local)
    if exp.track:
        _track_report(exp, out, args.only, failed)
    out.push_top()
    print(f"report: {out.uri + '/' + md.name if out.uri else md}")
    if failed:  # the report marks them; the command says so and fails
        print(f"error: {len(failed)} trial(s) failed (the report marks them):", file=sys.stderr)
        for r in failed:
            print(f"  {r.cell.name}: {r.error}", file=sys.stderr)
        return 1
    return 0


def _report(args) -> int:
    """``report DIR``: rewrite the grid's report (from object storage too), and publish it."""
    from plcql_ray.experiments.report import write_report

    out = Output.of(args.dir)
    try:
        out.check("report")
        out.pull()  # an output on object storage: its files, Tune's checkpoints left out
        md = write_report(out.local, shown=out.uri)
        out.push_top()
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"report: {out.uri + '/' + md.name if out.uri else md}")
    if args.publish:
        from plcql_ray.experiments.report import publish

        print(f"published: {publish(out.local, args.publish)}")
    return 0


def _plan(exp, args) -> str:
    """``--plan``: each cell's cost and the grid's, at the trials the runner would run at
    once on this machine (its cores plus the data tasks' CPU)."""
    import os

    from plcql_ray.experiments.plan import format_plan, plan
    from plcql_ray.experiments.runner import concurrent_trials, machine_description
    from plcql_ray.runstate import DATA_CPUS

    costs = plan(exp, device=args.plan_device)
    per_trial = max(
        c.trial["num_cpus_per_learner"] * max(1, c.trial["num_learners"]) for c in exp.cells
    )
    at_once = args.max_concurrent or concurrent_trials(
        float((os.cpu_count() or 2) + DATA_CPUS), float(per_trial)
    )
    return format_plan(exp, costs, at_once, args.plan_device, machine_description())


def _track_report(exp, out: Output, only: str | None, failed: list) -> None:
    """The grid's report as one more tracked run (continued by a later --resume)."""
    report = exp.track.start(
        f"{exp.name}-report",
        {
            "experiment": exp.name,
            "file": exp.path,
            "protocol": exp.protocol.name,
            "trials": len(exp.cells),
            "only": only,
        },
        out.local,
        group=exp.name,
        resume=True,
    )
    report.files(
        sorted(p for p in out.local.iterdir() if p.suffix in (".md", ".csv", ".jsonl", ".png"))
    )
    report.finish("FAILED" if failed else "FINISHED")


if __name__ == "__main__":
    sys.exit(main())
