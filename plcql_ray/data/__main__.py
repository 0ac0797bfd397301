"""``python -m plcql_ray.data``: collect, validate and inspect datasets.

Exit codes: 0 success, 2 invalid input or dataset (one line on stderr naming the file,
column or field and the problem).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from plcql_ray import storage
from plcql_ray.behaviour.store import MissingBundleError
from plcql_ray.core.config import ConfigError
from plcql_ray.data.schema import DatasetCard, DatasetError


def _cmd_collect(args) -> int:
    from plcql_ray.data.collect import collect

    card = collect(
        args.task,
        args.quality,
        args.transitions,
        args.out,
        seed=args.seed,
        shard_rows=args.shard_rows,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    print(f"wrote {card.transitions} transitions ({card.episodes} episodes) to {args.out}")
    return 0


def _cmd_build(args) -> int:
    from plcql_ray.data.cache import build
    from plcql_ray.data.validate import read_card

    if args.task == "all":
        from plcql_ray.behaviour.store import shipped_tasks

        tasks = shipped_tasks()
    else:
        tasks = [args.task]
    for task in tasks:
        paths = build(task, args.scale, args.seed, args.quality or None, progress=not args.quiet)
        for q, path in paths.items():
            card = read_card(path)  # the writer validated it before moving it into place
            score = card.normalised_score(card.returns["mean"])
            print(
                f"{task}/{q}: {card.transitions} transitions, {card.episodes} episodes, "
                f"mean return {card.returns['mean']:.2f}"
                + ("" if score is None else f", normalised {score:.1f}")
                + f"  ({path})",
                flush=True,
            )
    return 0


def _cmd_convert(args) -> int:
    from plcql_ray.data.convert import convert_cfcql_smac, convert_omar

    if args.source == "og-marl":
        from plcql_ray.data.ogmarl import convert_og_marl

        for card, why in convert_og_marl(
            args.src, args.out, args.uid, args.task, overwrite=args.overwrite
        ):
            uid = card.generator["og_marl"]["uid"]
            print(
                f"converted {args.src} ({uid}) -> {card.task}: {card.transitions} "
                f"transitions, {card.episodes} episodes"
                + (
                    f", {card.generator['og_marl']['dropped_steps']} last steps without a "
                    "next observation dropped"
                    if card.generator["og_marl"]["dropped_steps"]
                    else ""
                )
            )
            if why is not None:
                print(f"note: {why}: it trains without evaluation")
        return 0
    if args.uid is not None:
        raise ConfigError("--uid is for --from og-marl (a vault's dataset)")
    if args.source == "omar":
        card = convert_omar(
            args.src, args.out, args.task, args.episode_length, overwrite=args.overwrite
        )
    else:
        card = convert_cfcql_smac(args.src, args.out, args.task, overwrite=args.overwrite)
    print(
        f"converted {args.src} ({args.source}) -> {args.out}: {card.transitions} transitions, "
        f"{card.episodes} episodes, task {card.task}"
    )
    return 0


def _cmd_export(args) -> int:
    from plcql_ray.data.ogmarl import export_og_marl

    dest = export_og_marl(args.dataset, args.out, args.uid, overwrite=args.overwrite)
    print(
        f"exported {args.dataset} -> {dest} (OG-MARL vault {Path(args.out).name}, uid {dest.name})"
    )
    return 0


def _cmd_validate(args) -> int:
    from plcql_ray.data.validate import validate_dataset

    if storage.is_uri(args.path):  # every shard and checksum, on a local copy
        import tempfile

        with tempfile.TemporaryDirectory(prefix="plcql-validate-") as tmp:
            try:
                storage.require_file(f"{args.path.rstrip('/')}/card.json", "dataset card")
                storage.download_dir(args.path, tmp)
            except storage.StorageError as e:
                raise DatasetError(str(e)) from None
            try:
                card = validate_dataset(tmp)
            except DatasetError as e:  # name the remote files, not the local copy
                raise DatasetError(str(e).replace(tmp, args.path.rstrip("/"))) from None
    else:
        card = validate_dataset(args.path)
    print(
        f"{args.path}: OK ({card.transitions} transitions, {card.episodes} episodes, "
        f"{len(card.shards)} shard(s))"
    )
    return 0


def describe(card: DatasetCard) -> str:
    """A person-readable summary of a card."""
    r = card.returns
    ref = card.reference_returns
    lines = [
        f"task            {card.task}   quality {card.quality}   format v{card.format_version}",
        f"agents          {card.n_agents}: {', '.join(card.agent_ids)}",
        f"obs sizes       {card.obs_sizes}   state size {card.state_size}",
    ]
    if card.discrete:
        lines.append(f"actions         discrete, {card.num_actions} per agent")
    else:
        lines.append(
            f"actions         continuous, sizes {card.action_sizes}, bounds "
            f"[{min(min(x) for x in card.action_low)}, {max(max(x) for x in card.action_high)}]"
        )
    lines += [
        f"episodes        {card.episodes}   transitions {card.transitions}   "
        f"episode length {card.episode_length}",
        "episode return  "
        + "  ".join(f"{k} {r.get(k, float('nan')):.3f}" for k in ("mean", "std", "min", "max")),
        f"reference       random {ref.get('random')}   expert {ref.get('expert')}",
    ]
    score = card.normalised_score(r["mean"]) if r else None
    lines.append(
        "normalised      "
        + (f"{score:.1f}" if score is not None else "n/a (no expert reference yet)")
    )
    lines += [
        f"behaviour       {card.behaviour_policy}   seed {card.seed}",
        f"reward          {card.reward}",
        f"env             {json.dumps(card.env_settings, sort_keys=True)}",
        f"generator       {json.dumps(card.generator, sort_keys=True)}",
        f"shards          {len(card.shards)}: "
        + ", ".join(f"{s['file']} ({s['rows']} rows)" for s in card.shards),
    ]
    return "\n".join(lines)


def _cmd_info(args) -> int:
    from plcql_ray.data.reader import load_arrays, load_card

    card = load_card(args.path)
    arrays = load_arrays(args.path, columns=["reward", "episode_id", "terminated", "truncated"])
    stats = {
        "reward_per_step": {
            "mean": float(arrays["reward"].mean()),
            "std": float(arrays["reward"].std()),
        },
        "terminated_episodes": int(arrays["terminated"].sum()),
        "truncated_episodes": int(arrays["truncated"].sum()),
    }
    if args.json:
        print(json.dumps({"card": card.to_dict(), "stats": stats}, indent=2, sort_keys=True))
    else:
        print(describe(card))
        print(
            f"reward/step     mean {stats['reward_per_step']['mean']:.4f}  "
            f"std {stats['reward_per_step']['std']:.4f}"
        )
        print(
            f"episode ends    {stats['terminated_episodes']} terminated, "
            f"{stats['truncated_episodes']} truncated"
        )
    return 0


def _cmd_list(args) -> int:
    """Datasets in the cache: task, quality, transitions, episodes, mean return, normalised
    score, the behaviour's win rate (SMAX), size."""
    from plcql_ray.data.cache import scale_label
    from plcql_ray.data.validate import read_card
    from plcql_ray.paths import cache_dir

    root = Path(args.root) if args.root else cache_dir() / "datasets"
    rows = []
    for card_path in sorted(root.glob("*/*/card.json")):
        try:
            card = read_card(card_path.parent)
        except DatasetError as e:
            rows.append((str(card_path.parent), "unreadable", str(e), "", "", "", "", "", ""))
            continue
        size = sum(p.stat().st_size for p in card_path.parent.glob("part-*.parquet"))
        score = card.normalised_score(card.returns.get("mean", 0.0))
        rows.append(
            (
                card.task,
                card.quality,
                scale_label(card_path.parent, card.quality),
                str(card.transitions),
                str(card.episodes),
                f"{card.returns.get('mean', float('nan')):.2f}",
                "n/a" if score is None else f"{score:.1f}",
                f"{card.returns['win_rate']:.2f}" if "win_rate" in card.returns else "-",
                f"{size / 2**20:.1f} MiB",
            )
        )
    if not rows:
        print(f"no datasets under {root}")
        return 0
    from plcql_ray.data.collect import ALL_QUALITIES as QUALITIES
    from plcql_ray.envs import list_tasks

    order = {t: i for i, t in enumerate(list_tasks())}
    rows.sort(
        key=lambda r: (
            order.get(r[0], len(order)),
            r[0],
            QUALITIES.index(r[1]) if r[1] in QUALITIES else 9,
            r[2],
        )
    )
    head = (
        "task",
        "quality",
        "scale",
        "transitions",
        "episodes",
        "mean return",
        "normalised",
        "win rate",
        "size",
    )
    if args.markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for r in rows:
            print("| " + " | ".join(r) + " |")
        return 0
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    for r in [head, *rows]:
        print("  ".join(x.ljust(w) for x, w in zip(r, widths)))
    print(f"({root})")
    return 0


def _cmd_reference(args) -> int:
    if args.update_bundle:
        from plcql_ray.behaviour.pipeline import remeasure_references

        remeasure_references(args.task, args.episodes)
        return 0
    if args.policy == "random":
        from plcql_ray.data.collect import evaluate_random_returns

        r = evaluate_random_returns(args.task, args.episodes, args.seed)
    else:
        from plcql_ray.behaviour.rollout import rollout_returns
        from plcql_ray.behaviour.store import load_bundle
        from plcql_ray.envs import get_task

        task = get_task(args.task)
        pol = load_bundle(args.task).policy(args.policy, task)
        r = rollout_returns(task, pol, args.episodes, args.seed)
    print(
        json.dumps(
            {
                "task": args.task,
                "policy": args.policy,
                "episodes": args.episodes,
                "mean": float(r.mean()),
                "std": float(r.std()),
            }
        )
    )
    return 0


def _cmd_train_behaviour(args) -> int:
    from plcql_ray.behaviour.pipeline import train_behaviour
    from plcql_ray.behaviour.settings import settings_for
    from plcql_ray.behaviour.store import PACKAGE_DIR
    from plcql_ray.paths import cache_dir

    st = settings_for(args.task)
    for name in ("steps", "opponent_steps", "start_steps", "seed", "snapshots"):
        if getattr(args, name) is not None and hasattr(st, name):
            setattr(st, name, getattr(args, name))
    out = PACKAGE_DIR if args.ship else Path(args.out or cache_dir() / "behaviour")
    train_behaviour(args.task, out, st, progress=not args.quiet)
    if not args.ship:
        print(f"to build datasets with these weights: export PLCQL_RAY_BEHAVIOUR_DIR={out}")
    return 0


def _cmd_demo(args) -> int:
    """Collect (once, cached) a random mpe/spread dataset, validate it, print its card."""
    from plcql_ray.data.collect import collect
    from plcql_ray.data.validate import validate_dataset
    from plcql_ray.paths import dataset_cache_path

    path = dataset_cache_path("mpe/spread", "random", "demo")
    if not (path / "card.json").exists():
        collect("mpe/spread", "random", 5000, path, seed=0, overwrite=True)
    card = validate_dataset(path)
    print(f"dataset: {path}")
    print(describe(card))
    return 0


def _cmd_render(args) -> int:
    from plcql_ray import render

    render.check_target(args.out)
    frames, ret = render.replay_dataset(args.dataset, args.episode)
    render.write(frames, args.out, args.fps)
    print(f"episode {args.episode}: {len(frames) - 1} steps, return {ret:.2f}: {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m plcql_ray.data",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="cmd", required=True)

    _add_making_commands(sub)
    _add_other_commands(sub)
    return p


def _cmd_rllib_study(args) -> int:
    from plcql_ray.behaviour.rllib_study import rllib_ppo_study

    return rllib_ppo_study(args)


def _add_making_commands(sub) -> None:
    """The commands that make datasets: collect, build, convert."""
    c = sub.add_parser("collect", help="roll out a behaviour policy and write a dataset")
    c.add_argument("--task", required=True, help="task id, e.g. mpe/spread")
    c.add_argument(
        "--quality",
        required=True,
        help="random, medium-replay, medium, expert or mixed (medium and expert "
        "in equal parts, CFCQL's SMAC recipe)",
    )
    c.add_argument(
        "--transitions",
        type=int,
        help="at least this many transitions (whole episodes); medium-replay "
        "defaults to every step the learner took until medium",
    )
    c.add_argument("--out", required=True, help="output dataset directory (must not exist)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--shard-rows", type=int, default=100_000, help="target rows per shard")
    c.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(fn=_cmd_collect)

    bd = sub.add_parser(
        "build",
        help="the four qualities of a task into the cache (random, "
        "medium-replay, medium, expert; SMAX: medium-replay, "
        "medium, expert, mixed)",
    )
    bd.add_argument(
        "--task",
        required=True,
        help="task id, or 'all' for every task with shipped behaviour policies",
    )
    bd.add_argument(
        "--scale",
        default="small",
        choices=("small", "paper"),
        help="small: 50k transitions per quality; paper: OMAR's sizes (1M)",
    )
    bd.add_argument("--seed", type=int, default=0)
    bd.add_argument(
        "--quality", action="append", help="only this quality (repeatable; default: all four)"
    )
    bd.add_argument("--quiet", action="store_true", help="no progress bars")
    bd.set_defaults(fn=_cmd_build)

    cv = sub.add_parser(
        "convert", help="convert OMAR or CFCQL-SMAC files, or OG-MARL vaults, into this format"
    )
    cv.add_argument(
        "--from", dest="source", required=True, choices=("omar", "cfcql-smac", "og-marl")
    )
    cv.add_argument(
        "src",
        help="OMAR directory of .npy files, CFCQL SMAC .h5 file, or OG-MARL "
        "vault directory (<name>.vlt, or one of its uids)",
    )
    cv.add_argument(
        "--uid",
        help="og-marl: the vault's dataset (e.g. Good, Medium, Poor, "
        "Replay), or 'all' (each into OUT/<uid>); default: its only one",
    )
    cv.add_argument("--out", required=True, help="output dataset directory (must not exist)")
    cv.add_argument(
        "--task",
        help="registered task to check against and take the card from "
        "(else the data's own description)",
    )
    cv.add_argument(
        "--episode-length",
        type=int,
        help="OMAR: steps per episode (default: the task's, else 25 for MPE)",
    )
    cv.add_argument("--overwrite", action="store_true")
    cv.set_defaults(fn=_cmd_convert)


def _add_other_commands(sub) -> None:
    """The commands that export, check, show, train behaviour policies and render."""
    ex = sub.add_parser("export", help="write a dataset as an OG-MARL vault (flashbax's Vault)")
    ex.add_argument("--to", dest="target", required=True, choices=("og-marl",))
    ex.add_argument("dataset", help="dataset directory or URI")
    ex.add_argument(
        "--out", required=True, help="vault directory (<name>.vlt); the dataset goes into OUT/<uid>"
    )
    ex.add_argument("--uid", help="the vault uid (default: the dataset's quality)")
    ex.add_argument("--overwrite", action="store_true", help="replace OUT/<uid> if it exists")
    ex.set_defaults(fn=_cmd_export)

    v = sub.add_parser("validate", help="check a dataset completely (exit 2 if unsound)")
    v.add_argument("path")
    v.set_defaults(fn=_cmd_validate)

    i = sub.add_parser("info", help="show a dataset's card and statistics")
    i.add_argument("path")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(fn=_cmd_info)

    d = sub.add_parser("demo", help="collect, validate and describe a small mpe/spread dataset")
    d.set_defaults(fn=_cmd_demo)

    ls = sub.add_parser("list", help="datasets in the cache, with sizes and mean returns")
    ls.add_argument("--root", help="datasets directory (default: the cache)")
    ls.add_argument("--markdown", action="store_true", help="print a Markdown table")
    ls.set_defaults(fn=_cmd_list)

    tb = sub.add_parser(
        "train-behaviour", help="train a task's behaviour policies online (expert/medium/replay)"
    )
    tb.add_argument("--task", required=True)
    tb.add_argument("--steps", type=int, help="env steps of the learners (default per task)")
    tb.add_argument("--opponent-steps", type=int, help="env steps co-training fixed opponents")
    tb.add_argument("--start-steps", type=int, help="uniform-random warm-up steps")
    tb.add_argument("--snapshots", type=int, help="evaluated snapshots over training")
    tb.add_argument("--seed", type=int)
    tb.add_argument("--out", help="bundle directory (default: <cache>/behaviour)")
    tb.add_argument(
        "--ship",
        action="store_true",
        help="write into the package's weights directory (maintainers)",
    )
    tb.add_argument("--quiet", action="store_true")
    tb.set_defaults(fn=_cmd_train_behaviour)

    rd = sub.add_parser(
        "render",
        help="watch one of the dataset's episodes (its logged "
        "actions replayed in the environment) as a GIF/MP4",
    )
    rd.add_argument("dataset", help="dataset directory or URI")
    rd.add_argument("--episode", type=int, default=0, help="episode index (default 0)")
    rd.add_argument(
        "--out", required=True, help="output file (.gif, or .mp4 with the [render] extra)"
    )
    rd.add_argument("--fps", type=int, default=10)
    rd.set_defaults(fn=_cmd_render)

    r = sub.add_parser("reference", help="measure a reference return (random, medium, expert)")
    r.add_argument("--task", required=True)
    r.add_argument("--policy", default="random", choices=("random", "medium", "expert"))
    r.add_argument(
        "--update-bundle",
        action="store_true",
        help="re-measure expert and medium with --episodes and record them in the "
        "behaviour bundle's JSON",
    )
    r.add_argument("--episodes", type=int, default=1000)
    r.add_argument("--seed", type=int, default=0)
    r.set_defaults(fn=_cmd_reference)
    b = sub.add_parser(
        "rllib-study",
        help="RLlib PPO on a task's env for a time budget (behaviour-policy study)",
    )
    b.add_argument("--task", default="mpe/spread")
    b.add_argument("--minutes", type=float, default=5.0)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--json", help="write the rows here")
    b.set_defaults(fn=_cmd_rllib_study)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ConfigError, DatasetError, MissingBundleError) as e:  # the user's input: one line
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
