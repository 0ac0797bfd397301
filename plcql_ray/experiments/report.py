"""``report DIR``: tables, confidence intervals and curves of an experiment's trials.

Reads only what the runs wrote (Tune's per-trial ``result.json`` and the runner's
``experiment.json``); no number is typed in. Per cell (task, quality, variant label):
the run score over seeds as mean ± standard deviation and a 95% percentile-bootstrap CI
of the mean (the seeds' range below ``stats.MIN_CI_SEEDS`` seeds, said so), the last
evaluation alone beside it, and the compute the cell used. Across tasks: each variant's
IQM with a 95% stratified-bootstrap CI (``stats``). Pictures: per task, the evaluation
curves (mean and the same interval over seeds, one line per variant) and the PAR
policy's ``E[k | s']`` for the variants that learn k.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import platform
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plcql_ray.experiments import stats
from plcql_ray.experiments.spec import GRID_FILE, PROTOCOLS, Cell, grid_parts

# every finished trial's record, written beside the report and published with it:
# what ``run --adopt`` takes into another output (another machine's, a later session's)
TRIALS_FILE = "trials.jsonl"


@dataclass
class RunRecord:
    """One trial as its results say: its evaluations and what it cost."""

    cell: Cell
    evals: list[tuple[float, float]] = field(default_factory=list)  # (updates, value)
    expected_k: list[tuple[float, float]] = field(default_factory=list)
    iterations: int = 0
    target_iterations: int = 0
    time_s: float = 0.0
    cpus: float = 0.0
    gpus: float = 0.0
    metric: str = "score"  # "score" (normalised), "win_rate" (SMAX) or "return"
    final: dict[str, float] = field(default_factory=dict)  # learner metrics, last iteration
    machine: str = ""  # the machine it ran on, as its grid file describes it
    dataset_sha256: str = ""  # SHA-256 of the decoded values of the dataset it trained on
    error: str = ""  # the one-line cause, for a trial that failed for good (Tune gave up)

    def to_dict(self) -> dict[str, Any]:
        """The record as one line of ``trials.jsonl`` holds it."""
        return {
            "cell": self.cell.to_dict(),
            "evals": [list(e) for e in self.evals],
            "expected_k": [list(e) for e in self.expected_k],
            "iterations": self.iterations,
            "target_iterations": self.target_iterations,
            "time_s": self.time_s,
            "cpus": self.cpus,
            "gpus": self.gpus,
            "metric": self.metric,
            "final": dict(self.final),
            "machine": self.machine,
            "dataset_sha256": self.dataset_sha256,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunRecord:
        return cls(
            cell=Cell.from_dict(d["cell"]),
            evals=[(float(u), float(v)) for u, v in d.get("evals") or []],
            expected_k=[(float(u), float(v)) for u, v in d.get("expected_k") or []],
            iterations=int(d["iterations"]),
            target_iterations=int(d["target_iterations"]),
            time_s=float(d.get("time_s", 0.0)),
            cpus=float(d.get("cpus", 0.0)),
            gpus=float(d.get("gpus", 0.0)),
            metric=str(d.get("metric", "score")),
            final={k: float(v) for k, v in (d.get("final") or {}).items()},
            machine=str(d.get("machine", "")),
            dataset_sha256=str(d.get("dataset_sha256", "")),
        )

    @property
    def finished(self) -> bool:
        return self.target_iterations > 0 and self.iterations >= self.target_iterations

    @property
    def failed(self) -> bool:
        return bool(self.error) and not self.finished

    def score(self, last: int) -> float:
        vals = [v for _, v in self.evals[-last:]]
        return float(np.mean(vals)) if vals else float("nan")

    @property
    def last_eval(self) -> float:
        return self.evals[-1][1] if self.evals else float("nan")


def read_records(path: str | Path) -> list[RunRecord]:
    """The records of a ``trials.jsonl`` (one JSON object per line), each line checked:
    a line that is not a trial's record is a ConfigError naming the file and the line."""
    from plcql_ray.core.config import ConfigError

    path = Path(path)
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(RunRecord.from_dict(json.loads(line)))
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError(
                f"{path}:{i}: not a trial record as `report` writes them "
                f"({TRIALS_FILE}: cell, evals, iterations, "
                f"target_iterations, ...): {type(e).__name__}: {e}"
            ) from None
    return out


def write_records(records: list[RunRecord], path: Path) -> None:
    """``records`` into ``path``, one line each, replacing it whole or not at all."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r.to_dict()) + "\n" for r in records))
    os.replace(tmp, path)


def _learner(row: dict[str, Any]) -> dict[str, Any]:
    return (row.get("learners") or {}).get("default_policy") or {}


def error_cause(text: str) -> str:
    """The one-line cause in a traceback Tune saved (its last ``SomeError: ...`` line)."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    causes = [ln for ln in lines if re.match(r"^[\w.]+(Error|Exception|Exit)\b.*", ln)]
    return (causes or lines or ["unknown error"])[-1][:300]


def read_trial(trial_dir: Path, cells: dict[str, Cell] | None = None) -> RunRecord | None:
    """A trial directory's record (None if it has neither result rows nor an error).
    ``cells``: the grid's cells by name, for a trial that failed before Tune wrote its
    parameters (its directory is named after its cell)."""
    params = trial_dir / "params.json"
    results = trial_dir / "result.json"
    err = trial_dir / "error.txt"  # Tune's record of the trial's last failure
    if params.exists():
        cell = Cell.from_dict(json.loads(params.read_text())["cell"])
    elif err.exists() and (cell := (cells or {}).get(trial_dir.name.rsplit("_", 1)[0])):
        pass
    else:
        return None
    rows: dict[int, dict[str, Any]] = {}
    for line in results.read_text().splitlines() if results.exists() else []:
        if line.strip():
            r = json.loads(line)
            rows[int(r["training_iteration"])] = r  # a retried iteration: its last report
    error = error_cause(err.read_text()) if err.exists() else ""
    if not rows:
        return (
            RunRecord(
                cell=cell,
                target_iterations=cell.trial["num_updates"] // cell.trial["eval_every"],
                error=error,
            )
            if error
            else None
        )
    rec = RunRecord(cell=cell, error=error)
    for it in sorted(rows):
        r = rows[it]
        ev = r.get("eval") or {}
        upd = float(_learner(r).get("num_updates", it * cell.trial["eval_every"]))
        if ev.get("iteration") == it:  # an evaluation that ran in this iteration
            if ev.get("win_rate") is not None:  # SMAC's measure on the SMAX maps
                rec.metric = "win_rate"
                rec.evals.append((upd, float(ev["win_rate"])))
            elif ev.get("score_mean") is not None:
                rec.evals.append((upd, float(ev["score_mean"])))
            elif ev.get("return_mean") is not None:
                rec.metric = "return"
                rec.evals.append((upd, float(ev["return_mean"])))
        ek = _learner(r).get("par/expected_k")
        if ek is not None and not (isinstance(ek, float) and math.isnan(ek)):
            rec.expected_k.append((upd, float(ek)))
    last = rows[max(rows)]
    lm = _learner(last)
    for k in DIAGNOSTICS:
        v = lm.get(k)
        if isinstance(v, int | float) and not (isinstance(v, float) and math.isnan(v)):
            rec.final[k] = float(v)
    ev = last.get("eval") or {}
    if ev.get("return_mean") is not None:
        rec.final["eval/return_mean"] = float(ev["return_mean"])
    for kind, v in (ev.get("per_kind") or {}).items():  # the testbed's exact values
        rec.final[f"value/{kind}"] = float(v)
    for k, v in lm.items():
        if k.startswith(("par/expected_k_", "par/replaced_")) and isinstance(v, int | float):
            rec.final[k] = float(v)
    exp = last.get("experiment") or {}
    rec.iterations = int(last["training_iteration"])
    rec.target_iterations = int(
        exp.get("iterations", cell.trial["num_updates"] // cell.trial["eval_every"])
    )
    # training time, plus the set-up of the process that ran the last iteration
    rec.time_s = float(last.get("time_total_s", 0.0)) + float(exp.get("setup_s", 0.0))
    rec.cpus, rec.gpus = float(exp.get("cpus", 0.0)), float(exp.get("gpus", 0.0))
    return rec


# learner metrics whose end-of-run values explain a score: the PAR policy's k, the
# critic's values against the evaluated return, the penalty's share of the critic loss
DIAGNOSTICS = (
    "par/expected_k",
    "q/mean",
    "q/target_mean",
    "losses/critic_td",
    "losses/penalty",
    "losses/critic",
    "actor/saturation",
)


def diagnostics(records: list[RunRecord], cells: list[Cell]) -> list[dict[str, Any]]:
    """Per (task, quality, label): the mean over finished seeds of each run's final
    E[k|s'], Q mean, TD loss, penalty, the penalty's share of the critic loss and the
    fraction of the actors' action components at a bound."""
    order = list(dict.fromkeys((c.task, c.quality, c.label) for c in cells))
    out = []
    for key in order:
        runs = [
            r for r in records if (r.cell.task, r.cell.quality, r.cell.label) == key and r.finished
        ]
        if not runs:
            continue

        def avg(name, runs=runs):
            v = [r.final[name] for r in runs if name in r.final]
            return float(np.mean(v)) if v else math.nan

        share = [
            r.final["losses/penalty"] / r.final["losses/critic"]
            for r in runs
            if r.final.get("losses/critic") and "losses/penalty" in r.final
        ]
        out.append(
            {
                "task": key[0],
                "quality": key[1],
                "variant": key[2],
                "expected_k": avg("par/expected_k"),
                "q_mean": avg("q/mean"),
                "eval_return": avg("eval/return_mean"),
                "td": avg("losses/critic_td"),
                "penalty": avg("losses/penalty"),
                "penalty_share": float(np.mean(share)) if share else math.nan,
                "saturation": avg("actor/saturation"),
            }
        )
    return out


def dataset_digest(path: str, key: str = "sha256") -> str | None:
    """SHA-256 over the dataset's shard checksums (in order), from its card; ``key``
    "content_sha256": over the shards' decoded-value digests instead (None for cards
    written before those were recorded)."""
    card = Path(path) / "card.json"
    if not card.exists():
        return None
    shards = json.loads(card.read_text()).get("shards") or []
    if not shards or any(key not in s for s in shards):
        return None
    h = hashlib.sha256()
    for s in shards:
        h.update(f"{s['file']}:{s[key]}\n".encode())
    return h.hexdigest()


def _fmt(x: float, nd: int = 1) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def summarise(
    records: list[RunRecord], cells: list[Cell], last: int, roles: dict[int, str] | None = None
) -> list[dict[str, Any]]:
    """One row per (task, quality, label) in the experiment's order; with seed ``roles``
    (seed -> "chose"/"confirm") one per role as well, the seeds that chose a setting
    apart from the fresh ones that confirm it."""
    roles = roles or {}
    by: dict[tuple[str, str, str, str], list[RunRecord]] = defaultdict(list)
    for r in records:
        by[(r.cell.task, r.cell.quality, r.cell.label, roles.get(r.cell.seed, ""))].append(r)
    order: list[tuple[str, str, str, str]] = []
    expected: dict[tuple[str, str, str, str], int] = defaultdict(int)
    for c in cells:
        key = (c.task, c.quality, c.label, roles.get(c.seed, ""))
        if key not in expected:
            order.append(key)
        expected[key] += 1
    rows = []
    for key in order:
        runs = sorted(by.get(key, []), key=lambda r: r.cell.seed)
        done = [r for r in runs if r.finished and r.evals]
        scores = [r.score(last) for r in done]
        lasts = [r.last_eval for r in done]
        m, lo, hi, interval = stats.seed_interval(scores)
        rows.append(
            {
                "task": key[0],
                "quality": key[1],
                "variant": key[2],
                "seed_role": key[3],
                "seeds_done": len(done),
                "seeds": expected[key],
                "metric": done[0].metric if done else "",
                "score_mean": m,
                "score_std": float(np.std(scores, ddof=1)) if len(scores) > 1 else math.nan,
                "ci_low": lo,
                "ci_high": hi,
                "interval": interval,
                "last_mean": float(np.mean(lasts)) if lasts else math.nan,
                "seed_scores": " ".join(
                    f"{s:.{2 if done and done[0].metric == 'win_rate' else 1}f}" for s in scores
                ),
                "cpu_hours": sum(r.time_s * r.cpus for r in runs) / 3600.0,
                "gpu_hours": sum(r.time_s * r.gpus for r in runs) / 3600.0,
                "status": _status(runs, len(done), expected[key]),
            }
        )
    return rows


def _status(runs: list[RunRecord], done: int, expected: int) -> str:
    failed = sum(r.failed for r in runs)
    if failed and failed == len(runs) == expected:
        return "failed"
    status = (
        "done" if done == expected else "not run" if not runs else f"{done}/{expected} seeds done"
    )
    return f"{status}, {failed} failed" if failed else status


def failures(records: list[RunRecord]) -> list[RunRecord]:
    """The trials that failed for good, in the order given."""
    return [r for r in records if r.failed]


def aggregate(rows_runs: dict[str, list[list[float]]]) -> list[dict[str, Any]]:
    """Per variant: IQM and mean across tasks with 95% stratified-bootstrap CIs."""
    out = []
    for label, groups in rows_runs.items():
        if not any(groups):
            continue
        q, qlo, qhi = stats.stratified_bootstrap_ci(groups, stats.iqm)
        m, mlo, mhi = stats.stratified_bootstrap_ci(groups, stats.mean)
        out.append(
            {
                "variant": label,
                "tasks": sum(1 for g in groups if g),
                "runs": sum(len(g) for g in groups),
                "iqm": q,
                "iqm_low": qlo,
                "iqm_high": qhi,
                "mean": m,
                "mean_low": mlo,
                "mean_high": mhi,
            }
        )
    return out


def _curve_band(runs: list[list[tuple[float, float]]]):
    """Updates, mean and interval over runs at the updates every run reached (95%
    bootstrap CI from ``stats.MIN_CI_SEEDS`` runs, else their range)."""
    if not runs:
        return None
    common = sorted(set.intersection(*[{u for u, _ in r} for r in runs]))
    if not common:
        return None
    xs, ms, los, his = [], [], [], []
    for u in common:
        vals = [dict(r)[u] for r in runs]
        m, lo, hi, _ = stats.seed_interval(vals, reps=500)
        xs.append(u), ms.append(m), los.append(lo), his.append(hi)
    return np.array(xs), np.array(ms), np.array(los), np.array(his)


def plot_task(
    records: list[RunRecord], labels: list[str], path: Path, title: str, par_labels: set[str]
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    metric = records[0].metric if records else "score"
    for label in labels:
        runs = [r for r in records if r.cell.label == label]
        band = _curve_band([r.evals for r in runs if r.evals])
        if band is not None:
            x, m, lo, hi = band
            (line,) = a1.plot(x, m, marker="o", ms=3, label=f"{label} (n={len(runs)})")
            a1.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2)
        if label in par_labels:
            band = _curve_band([r.expected_k for r in runs if r.expected_k])
            if band is not None:
                x, m, lo, hi = band
                (line,) = a2.plot(x, m, label=label)
                a2.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2)
    a1.set_xlabel("critic updates")
    a1.set_ylabel(
        {"score": "normalised score", "win_rate": "win rate"}.get(metric, "episode return")
    )
    a1.set_title(
        f"{title}\nevaluation, mean and 95% CI over seeds (range below {stats.MIN_CI_SEEDS})"
    )
    a1.legend(fontsize=7, loc="best")
    a2.set_xlabel("critic updates")
    a2.set_ylabel("E[k | s']")
    a2.set_title("PAR policy: expected agents replaced")
    if a2.lines:
        a2.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def grid_records(d: Path, meta: dict[str, Any]) -> list[RunRecord]:
    """Every trial of the grid in ``d`` (``meta``: its grid file): those its Tune parts
    ran (finished, running or failed) and those adopted from another output."""
    digests = {
        key: dataset_digest(path, "content_sha256") or ""
        for key, path in meta.get("datasets", {}).items()
    }
    cells = {c.name: c for c in map(Cell.from_dict, meta.get("cells", []))}
    records: list[RunRecord] = []
    for part in grid_parts(meta):
        if part.get("adopted_from"):  # records taken from another output's trials.jsonl
            records += read_records(d / part["dir"] / TRIALS_FILE)
            continue
        for p in sorted((d / part["dir"]).glob("*/")):
            if (r := read_trial(p, cells)) is not None:
                r.machine = meta.get("machine", "")
                r.dataset_sha256 = digests.get(f"{r.cell.task}|{r.cell.quality}", "")
                records.append(r)
    return records


def failed_trials(directory: str | Path) -> list[RunRecord]:
    """The trials of the grid in ``directory`` that failed for good."""
    d = Path(directory)
    return failures(grid_records(d, json.loads((d / GRID_FILE).read_text())))


def write_report(directory: str | Path, shown: str | None = None) -> Path:
    """Write results.md, results.csv and the PNGs into ``directory``; returns results.md.
    ``shown``: how the report's commands name the output (its URI, for a staging copy)."""
    from plcql_ray.core.config import CoreConfig

    d = Path(directory)
    meta_file = d / GRID_FILE
    if not meta_file.exists():
        from plcql_ray.core.config import ConfigError

        raise ConfigError(
            f"{shown or d}: no {GRID_FILE}; not an experiment directory made by "
            "`python -m plcql_ray.experiments run`"
        )
    meta = json.loads(meta_file.read_text())
    # the directory as the commands should name it: relative to here when it is below here,
    # so a published report names no path of the machine that made it
    rel = os.path.relpath(d.resolve())
    shown = shown or (rel if not rel.startswith("..") else str(d))
    cells = [Cell.from_dict(c) for c in meta["cells"]]
    parts = grid_parts(meta)
    records = grid_records(d, meta)
    order = {c.name: i for i, c in enumerate(cells)}
    write_records(
        sorted(
            (r for r in records if r.finished and r.cell.name in order),
            key=lambda r: order[r.cell.name],
        ),
        d / TRIALS_FILE,
    )
    last = cells[0].trial["last_evals"] if cells else 3
    roles = {int(k): v for k, v in (meta.get("seed_roles") or {}).items()}
    rows = summarise(records, cells, last, roles)

    labels = list(dict.fromkeys(c.label for c in cells))
    tasks = list(dict.fromkeys((c.task, c.quality) for c in cells))
    par_labels = {c.label for c in cells if CoreConfig.from_dict(c.training).method.par_policy}
    groups: dict[str, list[list[float]]] = {lb: [] for lb in labels}
    for task, quality in tasks:
        for lb in labels:
            done = [
                r
                for r in records
                if (r.cell.task, r.cell.quality, r.cell.label) == (task, quality, lb)
                and r.finished
                and r.evals
                and r.metric == "score"
            ]
            groups[lb].append([r.score(last) for r in done])
    agg = aggregate(groups)

    with open(d / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["task"])
        w.writeheader()
        w.writerows(rows)
    pictures = []
    for task, quality in tasks:
        recs = [r for r in records if (r.cell.task, r.cell.quality) == (task, quality)]
        if recs:
            name = f"curves_{task.replace('/', '-')}_{quality}.png"
            plot_task(recs, labels, d / name, f"{task} {quality}", par_labels)
            pictures.append(name)

    lines = _header_lines(meta, parts, shown, cells, records, roles, last)
    lines += _dataset_lines(meta)
    lines += _per_task_lines(rows)
    lines += _aggregate_lines(agg)
    lines += _diagnostic_lines(records, cells)
    lines += _per_kind_lines(records, cells, roles)
    if failures(records):
        lines += ["", "## Failed trials", "", "| trial | iterations | cause |", "|---|---|---|"]
        lines += [
            f"| {r.cell.name} | {r.iterations}/{r.target_iterations} | "
            f"{r.error.replace('|', '/')} |"
            for r in failures(records)
        ]
    total_cpu = sum(r["cpu_hours"] for r in rows)
    total_gpu = sum(r["gpu_hours"] for r in rows)
    lines += [
        "",
        f"Compute: {total_cpu:.2f} CPU-hours, {total_gpu:.2f} GPU-hours "
        "(trial wall time x the CPUs/GPUs its placement group held).",
        "",
    ]
    for p in pictures:
        lines += [f"![{p}]({p})", ""]
    md = d / "results.md"
    md.write_text("\n".join(lines))
    return md


def _header_lines(meta, parts, shown, cells, records, roles, last) -> list[str]:
    """The report's title and its list: file, commands, machine, evaluation, statistics."""
    t0 = cells[0].trial if cells else {}
    return [
        f"# Experiment `{meta['name']}`",
        "",
        f"- file: `{meta['file']}`; protocol `{meta['protocol']}`: "
        f"{meta.get('protocol_describe', '')}" + _scale_override(meta, cells),
        "- made by: "
        + ", ".join(_commands(meta, parts, shown))
        + f" then `python -m plcql_ray.experiments report {shown}`",
        *_not_run_line(meta, cells),
        *_roles_line(roles),
        f"- machine: {meta.get('machine', platform.processor() or platform.machine())}",
        *_adopted_line(parts, records),
        (
            f"- evaluation: the deterministic actors' exact value every "
            f"{t0.get('eval_every')} updates, per state kind and their mean (normalised: "
            "the score); a run's score is the mean of its last "
            f"{last} evaluations; 'last' is the final evaluation alone"
            if meta.get("protocol") == "testbed"
            else f"- evaluation: deterministic decentralised actors, {t0.get('eval_episodes')} "
            f"episodes every {t0.get('eval_every')} updates (episode seeds from "
            f"{t0.get('eval_seed')}, the same for every variant and seed); a run's score is "
            f"the mean of its last {last} evaluations (on SMAX maps: the win rate, the "
            "fraction of evaluation battles won, SMAC's measure); 'last' is the final "
            "evaluation alone"
        ),
        "- statistics: mean ± standard deviation over seeds; from "
        f"{stats.MIN_CI_SEEDS} seeds a 95% percentile-bootstrap CI of the mean over "
        "seeds (2,000 resamples), with fewer the seeds' range [min, max] (marked "
        "'range'; a bootstrap of 3 values is their range, not a 95% interval); across "
        "tasks the IQM and the mean "
        "with 95% stratified-bootstrap CIs (rliable's definitions, "
        "`plcql_ray/experiments/stats.py`)",
        "",
    ]


def _dataset_lines(meta: dict[str, Any]) -> list[str]:
    """Each dataset with the digests that identify it."""
    lines: list[str] = []
    lines += [
        "## Datasets",
        "",
        "| task | quality | path | SHA-256 of shard checksums | SHA-256 of the decoded values |",
        "|---|---|---|---|---|",
    ]
    for key, path in meta.get("datasets", {}).items():
        t, q = key.split("|")
        content = dataset_digest(path, "content_sha256")
        lines.append(
            f"| {t} | {q} | `{Path(path).name}` | `{dataset_digest(path) or '?'}` | "
            + (f"`{content}` |" if content else "— (card predates it) |")
        )
    return lines


def _per_task_lines(rows: list[dict[str, Any]]) -> list[str]:
    """One row per (task, quality, variant[, seed role])."""
    lines: list[str] = []
    lines += [
        "",
        "## Per task",
        "",
        "| task | quality | variant | seeds | score mean ± std | 95% CI or range | last | "
        "per-seed scores | CPU-h | GPU-h | status |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        nd = 2 if r["metric"] == "win_rate" else 1  # win rates are fractions
        lines.append(
            f"| {r['task']} | {r['quality']} | {r['variant']} | {r['seeds_done']}/{r['seeds']}"
            f"{' ' + r['seed_role'] if r['seed_role'] else ''} "
            f"| {_fmt(r['score_mean'], nd)} ± {_fmt(r['score_std'], nd)} | "
            f"{'range ' if r['interval'] == 'range' and r['seeds_done'] else ''}"
            f"[{_fmt(r['ci_low'], nd)}, {_fmt(r['ci_high'], nd)}] | {_fmt(r['last_mean'], nd)} | "
            f"{r['seed_scores'] or '—'} | {r['cpu_hours']:.2f} | {r['gpu_hours']:.2f} | "
            f"{r['status']} |"
        )
    return lines


def _aggregate_lines(agg: list[dict[str, Any]]) -> list[str]:
    """IQM and mean of the normalised scores across tasks, per variant."""
    lines: list[str] = []
    if agg:
        lines += [
            "",
            "## Across tasks (normalised scores)",
            "",
            "| variant | tasks | runs | IQM | 95% CI | mean | 95% CI |",
            "|---|---|---|---|---|---|---|",
        ]
        for a in agg:
            lines.append(
                f"| {a['variant']} | {a['tasks']} | {a['runs']} | {_fmt(a['iqm'])} | "
                f"[{_fmt(a['iqm_low'])}, {_fmt(a['iqm_high'])}] | {_fmt(a['mean'])} "
                f"| [{_fmt(a['mean_low'])}, {_fmt(a['mean_high'])}] |"
            )
    return lines


def _diagnostic_lines(records, cells) -> list[str]:
    """The runs' state at the end of training, per variant."""
    lines: list[str] = []
    diag = diagnostics(records, cells)
    if diag:
        lines += [
            "",
            "## Diagnostics at the end of training (means over finished seeds)",
            "",
            "E[k | s']: the PAR policy's expected agents replaced (fixed for the "
            "other variants); Q mean: the critic on dataset (s, a) (training reward "
            "scale, per step discounted) beside the evaluated episode return; penalty "
            "share: the conservative penalty's part of the critic loss; at a bound: the "
            "fraction of the actors' action components within 1% of the range from a "
            "bound on the training batches (continuous tasks; where tanh's gradient "
            "has vanished).",
            "",
            "| task | quality | variant | E[k \\| s'] | Q mean | eval return | TD loss | "
            "penalty | penalty share | at a bound |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for g in diag:
            lines.append(
                f"| {g['task']} | {g['quality']} | {g['variant']} | "
                f"{_fmt(g['expected_k'], 2)} | {_fmt(g['q_mean'], 2)} | "
                f"{_fmt(g['eval_return'], 2)} | {_fmt(g['td'], 3)} | "
                f"{_fmt(g['penalty'], 3)} | {_fmt(g['penalty_share'], 2)} | "
                f"{_fmt(g['saturation'], 3)} |"
            )
    return lines


def _commands(meta: dict[str, Any], parts: list[dict[str, Any]], shown: str) -> list[str]:
    """The commands that made the grid's parts: one per ``run``, ``--resume`` after the
    first, with the ``--only`` and ``--adopt`` each was given (an adopted part and the
    part started in the same command are one command)."""
    out = []
    for j, p in enumerate(parts):
        src = p.get("adopted_from") or p.get("adopt")
        if p.get("adopted_from") and j + 1 < len(parts) and parts[j + 1].get("adopt") == src:
            continue  # the next part's command adopted these
        out.append(
            f"`python -m plcql_ray.experiments run {meta['file']} --output {shown}"
            + (" --resume" if out else "")
            + (f" --adopt {src}" if src else "")
            + (f" --only '{p['only']}'" if p.get("only") else "")
            + "`"
        )
    return out


def _adopted_line(parts: list[dict[str, Any]], records: list[RunRecord]) -> list[str]:
    """Which trials came from another output, and the machines they ran on."""
    lines = []
    for p in parts:
        if not p.get("adopted_from"):
            continue
        names = set(p["cells"])
        machines = sorted({r.machine for r in records if r.cell.name in names} - {""})
        lines.append(
            f"- adopted: {len(names)} finished trial{'s' * (len(names) != 1)} "
            f"from `{p['adopted_from']}`, "
            "not rerun (their settings and their dataset's decoded values equal "
            "this grid's), run on: " + ("; ".join(machines) or "not recorded")
        )
    return lines


def _ranges(seeds: list[int]) -> str:
    """0, 1, 2, 5 -> "0-2, 5"."""
    out, run = [], []
    for s in sorted(seeds):
        if run and s == run[-1] + 1:
            run.append(s)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [s]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ", ".join(out)


def _roles_line(roles: dict[int, str]) -> list[str]:
    if not roles:
        return []
    chose = [s for s, r in roles.items() if r == "chose"]
    confirm = [s for s, r in roles.items() if r == "confirm"]
    return [
        f"- seeds: the settings were chosen on seeds {_ranges(chose) or '(elsewhere)'} "
        f"(rows marked 'chose'); seeds {_ranges(confirm)} are fresh and confirm them "
        "(rows marked 'confirm'): a chosen setting's figure is its confirm row, not "
        "the seeds that chose it"
    ]


def _scale_override(meta: dict[str, Any], cells: list[Cell]) -> str:
    """Where the file's ``trial`` sets another dataset scale than its protocol's."""
    proto = PROTOCOLS.get(meta.get("protocol", ""))
    scales = sorted({c.trial.get("dataset_scale") for c in cells} - {None})
    if proto is None or scales in ([], [proto.scale]):
        return ""
    return (
        f"; this grid's datasets: scale {', '.join(f'`{x}`' for x in scales)} "
        "(the file's `trial` override)"
    )


def _not_run_line(meta: dict[str, Any], cells: list[Cell]) -> list[str]:
    """The file's cells that no part of the grid holds (a grid run with ``--only``)."""
    ran = {c.name for c in cells}
    rest = [n for n in meta.get("file_cells") or [] if n not in ran]
    if not rest:
        return []
    return [
        f"- not run: {len(rest)} of the file's {len(meta['file_cells'])} cells "
        f"({', '.join(rest[:6])}{', ...' if len(rest) > 6 else ''}); "
        "`--resume` with the file, or with an `--only` naming them, adds them here"
    ]


def per_kind(
    records: list[RunRecord], cells: list[Cell], roles: dict[int, str] | None = None
) -> list[dict[str, Any]]:
    """The PAR testbed's final exact value and E[k | s'] per state kind, per (task,
    quality, label, seed role): mean and interval over finished seeds
    (``stats.seed_interval``)."""
    roles = roles or {}

    def key_of(c: Cell) -> tuple[str, str, str, str]:
        return c.task, c.quality, c.label, roles.get(c.seed, "")

    order = list(dict.fromkeys(key_of(c) for c in cells))
    out = []
    for key in order:
        runs = [r for r in records if key_of(r.cell) == key and r.finished]
        kinds = [
            k[len("value/") :] for k in (runs[0].final if runs else {}) if k.startswith("value/")
        ]
        if not kinds:
            continue
        row: dict[str, Any] = {
            "task": key[0],
            "quality": key[1],
            "variant": key[2],
            "seeds": len(runs),
            "seed_role": key[3],
            "kinds": {},
        }
        for kind in kinds:
            vals = [r.final[f"value/{kind}"] for r in runs]
            m, lo, hi, row["interval"] = stats.seed_interval(vals)
            ks = [
                r.final[f"par/expected_k_{kind}"]
                for r in runs
                if f"par/expected_k_{kind}" in r.final
            ]
            rates = []  # P(agent i replaced) in the kind's risky state, mean over seeds
            while all(f"par/replaced_{kind}_{len(rates)}" in r.final for r in runs):
                rates.append(
                    float(np.mean([r.final[f"par/replaced_{kind}_{len(rates)}"] for r in runs]))
                )
            row["kinds"][kind] = {
                "mean": m,
                "low": lo,
                "high": hi,
                "expected_k": float(np.mean(ks)) if ks else math.nan,
                "replaced": rates,
            }
        out.append(row)
    return out


def _per_kind_lines(
    records: list[RunRecord], cells: list[Cell], roles: dict[int, str] | None = None
) -> list[str]:
    rows = per_kind(records, cells, roles)
    if not rows:
        return []
    kinds = [k for k in rows[0]["kinds"] if k != "mean"]
    lines = [
        "",
        "## Per state kind (exact values at the end of training)",
        "",
        "The actors' exact return per kind of episode (the testbed's evaluation has no "
        "noise: the episode is deterministic given its kind) with its interval over "
        f"seeds (a 95% bootstrap CI from {stats.MIN_CI_SEEDS} seeds, else the range, "
        "marked), and E[k | s'], the agents the target replaces in that kind's risky "
        "state (the PAR policy's, or the fixed variants' k).",
        "",
        "| task | variant | seeds | "
        + " | ".join(f"{k} value | E[k \\| {k}]" for k in kinds)
        + " | mean value |",
        "|---|---|---|" + "---|---|" * len(kinds) + "---|",
    ]
    for r in rows:
        cellv = []
        tag = "range " if r.get("interval") == "range" else ""
        for k in kinds:
            v = r["kinds"][k]
            cellv.append(
                f"{v['mean']:.3f} {tag}[{v['low']:.3f}, {v['high']:.3f}] | "
                f"{_fmt(v['expected_k'], 2)}"
            )
        mv = r["kinds"].get("mean")
        seeds = f"{r['seeds']}" + (f" {r['seed_role']}" if r["seed_role"] else "")
        lines.append(
            f"| {r['task']} | {r['variant']} | {seeds} | "
            + " | ".join(cellv)
            + (
                f" | {mv['mean']:.3f} {tag}[{mv['low']:.3f}, {mv['high']:.3f}] |"
                if mv
                else " | — |"
            )
        )
    if any(r["kinds"][k]["replaced"] for r in rows for k in kinds):
        lines += [
            "",
            "Which agents the target replaces: P(agent i is replaced) in each "
            "kind's risky state, agents 0, 1, ... (E[k] / n each for a uniformly "
            "random subset), mean over seeds.",
            "",
            "| task | variant | " + " | ".join(f"{k}: P(replaced)" for k in kinds) + " |",
            "|---|---|" + "---|" * len(kinds),
        ]
        for r in rows:
            role = f" ({r['seed_role']})" if r["seed_role"] else ""
            lines.append(
                f"| {r['task']} | {r['variant']}{role} | "
                + " | ".join(
                    " / ".join(f"{v:.2f}" for v in r["kinds"][k]["replaced"]) or "—" for k in kinds
                )
                + " |"
            )
    return lines


PURPOSES = ("paper", "studies", "diagnostics")


def purpose(experiment_file: str) -> str | None:
    """The folder of ``experiments/`` an experiment file lives in (paper, studies,
    diagnostics), or None for a file elsewhere."""
    parts = Path(experiment_file).parts
    return next((p for p in parts[-2:-1] if p in PURPOSES), None)


def publish(directory: str | Path, docs: str | Path) -> Path:
    """Copy a written report and its pictures to ``docs/[<purpose>/]<name>.md`` and
    ``<name>/`` beside it (for the repository's docs: generated, never edited by hand);
    the purpose is the folder of ``experiments/`` the file came from."""
    import shutil

    d, docs = Path(directory), Path(docs)
    meta = json.loads((d / GRID_FILE).read_text())
    name = meta["name"]
    group = purpose(meta.get("file", ""))
    if group:  # docs/results/<paper|studies|diagnostics>/, as experiments/ is laid out
        docs = docs / group
    pics = docs / name
    pics.mkdir(parents=True, exist_ok=True)
    text = (d / "results.md").read_text()
    for png in sorted(d.glob("*.png")):
        shutil.copy2(png, pics / png.name)
        text = text.replace(f"]({png.name})", f"]({name}/{png.name})")
    shutil.copy2(d / "results.csv", pics / "results.csv")
    if (d / TRIALS_FILE).exists():  # what a later `run --adopt` continues from
        shutil.copy2(d / TRIALS_FILE, pics / TRIALS_FILE)
    out = docs / f"{name}.md"
    out.write_text(
        "<!-- generated by `python -m plcql_ray.experiments report --publish`; "
        "do not edit -->\n" + text
    )
    return out
