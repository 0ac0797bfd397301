"""``python -m plcql_ray.evaluate PATH``: score a trained policy in its task's environment.

PATH is a run directory (its newest intact checkpoint), a checkpoint directory, or a URI
of either. Plays ``--episodes`` deterministic episodes from ``--seed`` in parallel worker
processes, split as training's evaluation splits them (worker i plays its share from
seed + 1000 i), and prints the mean return and normalised score with 95% confidence
intervals (the win rate with its Wilson interval on SMAX). By default the seed and the
number of workers are those training's evaluation of this checkpoint used, so with the
same number of episodes it reports what training reported. Needs neither Ray nor the
dataset: the task, the agents and the reference returns come with the checkpoint.

``--render out.gif`` (or ``.mp4``) also records ``--render-episodes`` episodes (the
first ones of the evaluation), each frame captioned with the step and the return.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

DEBUG_ENV = "PLCQL_RAY_DEBUG"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m plcql_ray.evaluate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("path", help="run directory, checkpoint directory, or a URI of either")
    p.add_argument("--episodes", type=int, default=100, help="episodes to play (default 100)")
    p.add_argument(
        "--seed",
        type=int,
        help="first episode's seed (default: the seed of training's evaluation of this checkpoint)",
    )
    p.add_argument(
        "--workers",
        type=int,
        help="parallel worker processes (default: training's evaluation workers)",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print the result as JSON, with per-episode returns and lengths",
    )
    p.add_argument(
        "--out", help="write the JSON result (per-episode returns and lengths) to this file"
    )
    p.add_argument(
        "--render",
        metavar="FILE",
        help="also record episodes to FILE: .gif, "
        ".mp4 (with the [render] extra), or .png (a strip of a few frames)",
    )
    p.add_argument(
        "--render-episodes", type=int, default=1, metavar="K", help="episodes to record (default 1)"
    )
    p.add_argument(
        "--render-steps",
        type=int,
        metavar="N",
        help="record at most N steps of each episode (default: all)",
    )
    p.add_argument("--fps", type=int, default=10, help="frames per second of the recording")
    p.add_argument("--debug", action="store_true", help="tracebacks instead of one-line errors")
    return p


def mean_ci(x, confidence: float = 0.95) -> tuple[float, float]:
    """Student-t interval of a mean (the point itself for one value)."""
    import numpy as np
    from scipy import stats

    x = np.asarray(x, float)
    if len(x) < 2:
        return float(x.mean()), float(x.mean())
    half = stats.t.ppf(0.5 + confidence / 2, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    return float(x.mean() - half), float(x.mean() + half)


def _pool_runner(workers: int):
    """Shares in separate processes: forked on Linux (the environments and torch already
    imported, nothing run on torch's thread pools yet), spawned elsewhere."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    method = "fork" if sys.platform.startswith("linux") else "spawn"

    def run(fn, args_list):
        with ProcessPoolExecutor(
            max_workers=min(workers, len(args_list)), mp_context=multiprocessing.get_context(method)
        ) as pool:
            futures = [pool.submit(fn, *a) for a in args_list]
            return [f.result() for f in futures]

    return run


def evaluate_policy(policy, episodes: int, seed: int, workers: int):
    """The EvalResult of ``episodes`` episodes from ``seed`` over ``workers`` shares."""
    from plcql_ray.evaluation import evaluate

    return evaluate(
        policy.task,
        policy.spec,
        policy.core,
        policy.actor_state,
        episodes,
        workers,
        seed,
        card=policy.references,
        run_parts=_pool_runner(workers) if workers > 1 else None,
    )


def report(policy, res) -> dict[str, Any]:
    """The result as printed and kept: figures with their 95% CIs, per-episode values."""
    lo, hi = mean_ci(res.returns)
    out: dict[str, Any] = {
        "checkpoint": policy.checkpoint,
        "task": policy.task,
        "quality": policy.quality,
        "episodes": res.episodes,
        "seed": res.seed,
        "workers": res.workers,
        "return_mean": res.return_mean,
        "return_std": res.return_std,
        "return_ci95": [lo, hi],
        "score_mean": res.score_mean,
        "score_std": res.score_std,
        "score_ci95": None
        if res.score_mean is None
        else sorted([policy.normalised_score(lo), policy.normalised_score(hi)]),
        "win_rate": res.win_rate,
        "win_ci95": res.win_ci,
        "returns": list(res.returns),
        "lengths": list(res.lengths),
        "wins": None if res.wins is None else list(res.wins),
    }
    ev = policy.record.get("evaluated")
    if ev is not None:
        out["training_evaluation"] = ev
    return out


def _lines(r: dict[str, Any]) -> list[str]:
    lo, hi = r["return_ci95"]
    lines = [
        f"policy: {r['checkpoint']} ({r['task']} {r['quality']})",
        f"episodes: {r['episodes']} from seed {r['seed']} over {r['workers']} worker(s) "
        f"in {r['seconds']:.1f} s",
        f"return: {r['return_mean']:.2f} (95% CI [{lo:.2f}, {hi:.2f}]; std "
        f"{r['return_std']:.2f}; mean length {sum(r['lengths']) / len(r['lengths']):.1f})",
    ]
    if r["score_mean"] is not None:
        slo, shi = r["score_ci95"]
        lines.append(f"normalised score: {r['score_mean']:.1f} (95% CI [{slo:.1f}, {shi:.1f}])")
    else:
        lines.append("normalised score: n/a (no reference returns for this task)")
    if r["win_rate"] is not None:
        wlo, whi = r["win_ci95"]
        lines.append(f"win rate: {r['win_rate']:.3f} (95% Wilson CI [{wlo:.3f}, {whi:.3f}])")
    ev = r.get("training_evaluation")
    if ev is not None:
        same = (
            ev["seed"] == r["seed"]
            and ev["episodes"] == r["episodes"]
            and ev["workers"] == r["workers"]
        )
        lines.append(
            f"training's evaluation of this checkpoint: return {ev['return_mean']:.2f}"
            f" ({ev['episodes']} episodes from seed {ev['seed']}, {ev['workers']} "
            f"worker(s)" + ("; the same episodes)" if same else ")")
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    from plcql_ray.core.config import ConfigError
    from plcql_ray.policy import Policy, PolicyInputError

    try:
        if args.episodes < 1:
            raise ConfigError(f"--episodes {args.episodes}: expected at least 1")
        if args.render is not None:
            from plcql_ray import render

            render.check_target(args.render)
            if args.render_episodes < 1:
                raise ConfigError(f"--render-episodes {args.render_episodes}: expected >= 1")
        if args.out is not None and Path(args.out).is_dir():
            raise ConfigError(f"--out {args.out}: is a directory, expected a file name")
        policy = Policy.load(args.path)
        rec = policy.record
        seed = args.seed
        if seed is None:
            ev = rec.get("evaluated")
            seed = ev["seed"] if ev else rec["evaluation"]["seed_base"]
        workers = args.workers or (rec.get("evaluated") or rec["evaluation"])["workers"]
        if args.render is not None:
            from plcql_ray.envs import get_task

            render.render_env(get_task(policy.task)).close()  # renders at all: say so now
        import time

        t0 = time.perf_counter()
        res = evaluate_policy(policy, args.episodes, seed, max(1, workers))
        r = report(policy, res)
        r["seconds"] = time.perf_counter() - t0
        if args.render is not None:
            frames, _ = render.play(
                get_task(policy.task),
                lambda o, lg: policy.act(o, legal=None if lg is None else lg),
                args.render_episodes,
                seed,
                label=f"{policy.task}  ",
                max_steps=args.render_steps,
            )
            render.write(frames, args.render, args.fps)
            r["render"] = {"file": str(args.render), "frames": len(frames)}
    except (ConfigError, PolicyInputError) as e:
        if debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.out is not None:
        tmp = Path(f"{args.out}.tmp")
        tmp.write_text(json.dumps(r, indent=1) + "\n")
        os.replace(tmp, args.out)
    if args.json:
        print(json.dumps(r, indent=1))
    else:
        print("\n".join(_lines(r)))
        if args.render is not None:
            print(f"recording: {args.render} ({r['render']['frames']} frames)")
        if args.out is not None:
            print(f"per-episode results: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
