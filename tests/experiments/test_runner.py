"""The experiment runner end to end: experiments/smoke.yaml as Tune trials of PLCQL,
its report, and --resume keeping finished trials."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).parents[2]
pytestmark = [pytest.mark.ray, pytest.mark.timeout(900)]


def _run(args, env):
    return subprocess.run([sys.executable, "-m", "plcql_ray.experiments", *args], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=800)


def _smoke_file(tmp_path, dataset, **changes):
    """The shipped smoke file reading the session's small real spread dataset (instead
    of building the cached one), with ``changes``; returns (spec, its path, env)."""
    spec = yaml.safe_load((ROOT / "experiments" / "smoke.yaml").read_text())
    spec.update(changes)
    for t in spec["tasks"]:
        t["dataset"] = str(dataset)
    f = tmp_path / f"{spec['name']}.yaml"
    f.write_text(yaml.safe_dump(spec))
    env = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1"}
    env.pop("RAY_ADDRESS", None)
    return spec, f, env


def test_smoke_experiment_runs_reports_and_resumes(tmp_path, spread_dataset):
    spec, f, env = _smoke_file(tmp_path, spread_dataset)
    out = tmp_path / "out"
    # in two parts: the cells --only names, then the rest of the file with --resume
    p = _run(["run", str(f), "--output", str(out), "--only", "variant=cfcql"], env)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert [d.name.split("_")[0] for d in (out / "smoke").glob("mpe-*")] == \
        ["mpe-spread-random-cfcql-s0"]
    p = _run(["run", str(f), "--output", str(out), "--resume"], env)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "smoke-part2: 1 trials" in p.stdout
    assert [d.name.split("_")[0] for d in (out / "smoke-part2").glob("mpe-*")] == \
        ["mpe-spread-random-plcql-s0"]

    trials = sorted(out.glob("smoke*/mpe-spread-random-*"))
    assert len(trials) == 2
    scores = {}
    for d in trials:
        rows = [json.loads(x) for x in (d / "result.json").read_text().splitlines() if x]
        assert [r["training_iteration"] for r in rows] == [1, 2, 3]
        # one fresh evaluation per iteration, after 20, 40, 60 updates
        assert [r["eval"]["iteration"] for r in rows] == [1, 2, 3]
        assert [r["learners"]["default_policy"]["num_updates"] for r in rows] == [20, 40, 60]
        label = rows[-1]["experiment"]["label"]
        scores[label] = np.mean([r["eval"]["score_mean"] for r in rows])  # last 3 = all 3
        assert any(p.name.startswith("checkpoint_") for p in d.iterdir())
    with open(out / "results.csv") as fh:
        table = {r["variant"]: r for r in csv.DictReader(fh)}
    assert set(table) == {"plcql", "cfcql"}
    for label, s in scores.items():
        assert float(table[label]["score_mean"]) == pytest.approx(s)
        assert table[label]["status"] == "done" and table[label]["seeds_done"] == "1"
        assert float(table[label]["cpu_hours"]) > 0
    md = (out / "results.md").read_text()
    assert "mean of its last 3 evaluations" in md and "SHA-256" in md
    assert "--only 'variant=cfcql'`, `python -m plcql_ray.experiments run" in md
    from plcql_ray.experiments.report import dataset_digest

    digests = dataset_digest(spread_dataset), dataset_digest(spread_dataset, "content_sha256")
    assert all(d and len(d) == 64 for d in digests)
    assert f"`{digests[0]}` | `{digests[1]}` |" in md  # both digests in the datasets table
    assert (out / "curves_mpe-spread_random.png").stat().st_size > 10_000

    # --resume on a finished grid reruns nothing, and starts no Ray to find that out
    before = {d.name: (d / "result.json").read_text() for d in trials}
    (out / "results.csv").unlink()
    p = _run(["run", str(f), "--output", str(out), "--resume"], env)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "all 2 trials finished; nothing to resume" in p.stdout
    assert "Started a local Ray" not in p.stdout + p.stderr
    assert {d.name: (d / "result.json").read_text() for d in trials} == before
    assert (out / "results.csv").exists()  # the report is rewritten all the same

    # a file whose settings changed does not resume into the old grid
    spec["training"]["ensemble_size"] = 3
    f.write_text(yaml.safe_dump(spec))
    p = _run(["run", str(f), "--output", str(out), "--resume"], env)
    assert p.returncode == 2 and "experiment file changed" in p.stderr

    # report alone rewrites the same table, and publishes it for the docs
    (out / "results.csv").unlink()
    docs = tmp_path / "docs"
    p = _run(["report", str(out), "--publish", str(docs)], env)
    assert p.returncode == 0 and (out / "results.csv").exists()
    pub = (docs / "smoke.md").read_text()
    assert "(smoke/curves_mpe-spread_random.png)" in pub and "do not edit" in pub
    assert (docs / "smoke" / "curves_mpe-spread_random.png").exists()


def _descendants_named(pid: int, name: str) -> list[int]:
    import psutil

    try:
        procs = psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []
    out = []
    for c in procs:
        try:
            if name in " ".join(c.cmdline()):
                out.append(c.pid)
        except psutil.Error:
            pass
    return out


@pytest.mark.slow  # fault injection end to end: make test-all
def test_a_trial_killed_mid_training_is_retried_from_its_checkpoint(tmp_path,
                                                                     spread_dataset):
    import signal
    import time

    trial = yaml.safe_load((ROOT / "experiments" / "smoke.yaml").read_text())["trial"]
    _, f, env = _smoke_file(tmp_path, spread_dataset, name="retry",
                            variants={"plcql": {"variant": "plcql"}},
                            trial={**trial, "num_updates": 200, "eval_every": 20})  # 10 its
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "plcql_ray.experiments", "run", str(f),
                          "--output", str(out)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    results = None
    t0 = time.time()
    while time.time() - t0 < 400:
        found = list((out / "retry").glob("*/result.json"))
        if found and found[0].read_text().count("\n") >= 3:
            results = found[0]
            break
        time.sleep(0.5)
    assert results is not None, "the trial never reached its third iteration"
    victims = _descendants_named(p.pid, "ray::ExperimentTrial")
    assert victims
    for pid in victims:
        os.kill(pid, signal.SIGKILL)  # the trial's process dies mid-training
    log, _ = p.communicate(timeout=600)
    assert p.returncode == 0, log[-3000:]
    rows = [json.loads(x) for x in results.read_text().splitlines() if x]
    its = [r["training_iteration"] for r in rows]
    assert max(its) == 10 and sorted(set(its)) == list(range(1, 11))
    # restored, not restarted: the first iteration after the failure continues the count
    resumed = [r for r in rows if r.get("iterations_since_restore") == 1
               and r["training_iteration"] > 1]
    assert resumed, "the trial was rerun from scratch instead of from its checkpoint"
    assert rows[-1]["learners"]["default_policy"]["num_updates"] == 200
    with open(out / "results.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 1 and table[0]["seeds_done"] == "1" and table[0]["status"] == "done"
