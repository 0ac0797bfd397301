"""A training run's loop (train iterations, evaluations, checkpoints, metrics, curves)
and its outputs (result.json, metrics.csv, curves.png)."""

from __future__ import annotations

import csv
import json
import math
import os
import time
from pathlib import Path
from typing import Any

from plcql_ray.train_run import (
    EVALUATIONS,
    Run,
    Stopped,
    config_record,
    learner_died,
    recover_learners,
    save_checkpoint,
    sync_outputs,
    tensorboard_writer,
)


def _flat_metrics(result: dict[str, Any]) -> dict[str, float]:
    """The learner's metrics. Evaluations are added by the caller only on the rows where
    one ran (the algorithm's result repeats the latest one, for Tune)."""
    out = {}
    learner = result.get("learners", {}).get("default_policy", {})
    for k, v in learner.items():
        if isinstance(v, int | float) and not isinstance(v, bool):
            out[k] = float(v)
    return out


def plot_curves(
    rows: list[dict[str, float]], path: Path, has_score: bool, dataset_return: float | None = None
) -> None:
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
        ax3.errorbar(
            [r["num_updates"] for r in won],
            p,
            yerr=[[w - c[0] for w, c in zip(p, ci)], [c[1] - w for w, c in zip(p, ci)]],
            color="tab:red",
            marker="s",
            capsize=3,
            label="win rate (95% CI)",
        )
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
    writer = tensorboard_writer(run.out)
    bar = tqdm(total=total, initial=run.done, unit="upd", disable=quiet, dynamic_ncols=True)
    try:
        while run.done < total:
            n = min(per_iter, total - run.done)
            algo.updates_next_iteration = n
            t0 = time.time()
            try:
                result = algo.train()
            except Exception as e:
                if not learner_died(e) or run.failures >= run.max_failures:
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
                last_score = (
                    f"{ev.score_mean:.1f}"
                    if ev.score_mean is not None
                    else f"R={ev.return_mean:.1f}"
                )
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
                f"k {row.get('par/mean_k', float('nan')):.2f} score {last_score}"
            )
            if "eval/return_mean" in row:  # the curves so far, at every evaluation
                plot_curves(
                    run.rows,
                    run.out / "curves.png",
                    run.card.normalised_score(0.0) is not None,
                    run.card.returns.get("mean"),
                )
            if run.done % ck_every == 0 or run.done >= total or run.stop_signal:
                ck = save_checkpoint(algo, run.out, run.done)
                sync_outputs(run)
            if run.stop_signal:
                raise Stopped(run.stop_signal, run.done, ck)
    finally:
        bar.close()
        writer.close()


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
    plot_curves(
        rows,
        run.out / "curves.png",
        card.normalised_score(0.0) is not None,
        card.returns.get("mean"),
    )
    result = {
        "task": card.task,
        "quality": card.quality,
        "variant": run.cfg.core_config().variant,
        "dataset": run.dataset,
        "dataset_return_mean": card.returns.get("mean"),
        "dataset_score": card.normalised_score(card.returns["mean"]) if card.returns else None,
        "reference_returns": card.reference_returns,
        "final_evaluation": "evaluation after the last update (not the best one)",
        "score_mean": final.get("eval/score_mean"),
        "score_std": final.get("eval/score_std"),
        "return_mean": final.get("eval/return_mean"),
        "return_std": final.get("eval/return_std"),
        "eval_episodes": final.get("eval/episodes"),
        # tasks with a win flag (SMAX): the fraction of evaluation episodes won, 95% CI
        "win_rate": final.get("eval/win_rate"),
        "win_ci": final.get("eval/win_ci"),
        "updates": done,
        "num_learners": run.s["num_learners"],
        "learner_nodes": run.algo.learner_nodes,
        "wall_time_s": time.time() - run.t_start,
        "train_time_s": run.train_time,
        "updates_per_s": ((done - run.start) / run.train_time) if run.train_time else None,
        "setup_s": run.setup_s,
        "dataset_verification": run.verification,
        "speed": run.speed,
        "ray": run.mode,
        "config": config_record(run),
    }
    tmp = run.out / "result.json.tmp"
    try:
        tmp.write_text(json.dumps(result, indent=2, default=str) + "\n")
    except OSError:
        tmp.unlink(missing_ok=True)  # never a partial result.json (or its temporary)
        raise
    os.replace(tmp, run.out / "result.json")
    return result


def final_line(result: dict[str, Any], card) -> str:
    if result["return_mean"] is None:
        return "not evaluated (no registered environment)"
    score = (
        f"normalised score {result['score_mean']:.1f} ± {result['score_std']:.1f}"
        if result["score_mean"] is not None
        else "normalised score n/a (no reference returns)"
    )
    wins = (
        ""
        if result.get("win_rate") is None
        else (
            f"; win rate {result['win_rate']:.2f} (95% CI {result['win_ci'][0]:.2f}-"
            f"{result['win_ci'][1]:.2f})"
        )
    )
    return (
        f"final return {result['return_mean']:.2f} ± {result['return_std']:.2f} "
        f"(dataset mean {card.returns.get('mean'):.2f}); {score}{wins}"
    )
