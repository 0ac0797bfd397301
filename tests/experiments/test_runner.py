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

from tests.conftest import s3_keys

ROOT = Path(__file__).parents[2]
# the limits guard against a hang: on two loaded cores one grid here has taken 12 minutes
pytestmark = [pytest.mark.ray, pytest.mark.timeout(1800)]


def _run(args, env, cwd=ROOT):
    return subprocess.run(
        [sys.executable, "-m", "plcql_ray.experiments", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=800,
    )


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


def test_smoke_experiment_on_object_storage_runs_reports_and_resumes(s3, tmp_path, spread_dataset):
    """The grid in a bucket (moto's S3 server): Tune's trials and the runner's files go
    there and nothing under the working directory; with the local Ray and Tune state and
    the staging copy deleted, ``--resume`` from the bucket finishes the grid, each trial
    run once; ``report`` reads the bucket."""
    import shutil
    import tempfile

    from mlflow.tracking import MlflowClient

    from plcql_ray import storage
    from tests.tracked import mlflow_runs, wandb_offline_runs

    # tracked in MLflow (a SQLite store here) and W&B (offline), as the file asks
    spec, f, env = _smoke_file(tmp_path, spread_dataset, track=["mlflow", "wandb"])
    ml_uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    MlflowClient(ml_uri).create_experiment(
        "plcql_ray", artifact_location=(tmp_path / "mlruns").as_uri()
    )
    env.update(
        MLFLOW_TRACKING_URI=ml_uri,
        WANDB_MODE="offline",
        WANDB_SILENT="true",
        WANDB_DIR=str(tmp_path / "wandb"),
    )
    work = tmp_path / "work"  # the commands' working directory: nothing may appear here
    work.mkdir()
    env["PLCQL_RAY_CACHE"] = str(tmp_path / "cache")  # the staging copies
    ray_tmp = tempfile.mkdtemp(prefix="rt", dir="/tmp")  # short: Ray's socket paths
    env["RAY_TMPDIR"] = ray_tmp
    uri = "s3://plcql/grids/smoke"
    # in two parts: the cells --only names, then the rest of the file with --resume
    p = _run(["run", str(f), "--output", uri, "--only", "variant=cfcql"], env, cwd=work)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert f"report: {uri}/results.md" in p.stdout
    keys = s3_keys(s3, "grids/smoke/")
    assert {"experiment.json", "results.md", "results.csv", "trials.jsonl"} <= set(keys)
    assert any(
        k.startswith("smoke/mpe-spread-random-cfcql-s0_") and "/checkpoint_" in k for k in keys
    )
    shutil.rmtree(ray_tmp)  # the driver's Ray session and Tune's local experiment state
    shutil.rmtree(tmp_path / "cache" / "staging")
    p = _run(["run", str(f), "--output", uri, "--resume"], env, cwd=work)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "smoke-part2: 1 trials" in p.stdout
    assert list(work.iterdir()) == []
    # one tracked run per trial (its cell, resolved fields, results and files) and one
    # for the report, continued by --resume
    runs = {r["name"]: r for r in mlflow_runs(ml_uri)}
    assert set(runs) == {"smoke-report"} | {n for n in runs if n.startswith("mpe-spread-")}
    trial_runs = [r for n, r in runs.items() if n != "smoke-report"]
    assert sorted(r["params"]["cell/label"] for r in trial_runs) == ["cfcql", "plcql"]
    for r in trial_runs:
        assert r["status"] == "FINISHED"
        assert r["params"]["resolved/ensemble_size"] == str(spec["training"]["ensemble_size"])
        assert sorted(r["metrics"]["eval/score_mean"]) == [1, 2, 3]
        assert "result.json" in r["artifacts"] and "params.json" in r["artifacts"]
    assert {"results.md", "results.csv", "trials.jsonl"} <= set(runs["smoke-report"]["artifacts"])
    wb = wandb_offline_runs(tmp_path / "wandb")
    trial_wb = [w for w in wb if w["name"] != "smoke-report"]
    assert sorted(w["config"]["cell"]["label"] for w in trial_wb) == ["cfcql", "plcql"]
    assert all(len(w["history"]) == 3 and w["group"] == "smoke" for w in trial_wb)
    assert all(
        w["config"]["resolved"]["ensemble_size"] == spec["training"]["ensemble_size"]
        for w in trial_wb
    )
    reports = [w for w in wb if w["name"] == "smoke-report"]
    assert len(reports) == 2 and len({w["id"] for w in reports}) == 1  # resumed, one run
    assert "results.md" in reports[-1]["files"]

    out = tmp_path / "bucket"  # what the bucket holds, to look at
    storage.download_dir(uri, out)
    assert [d.name.split("_")[0] for d in (out / "smoke").glob("mpe-*")] == [
        "mpe-spread-random-cfcql-s0"
    ]
    assert [d.name.split("_")[0] for d in (out / "smoke-part2").glob("mpe-*")] == [
        "mpe-spread-random-plcql-s0"
    ]
    trials = sorted(out.glob("smoke*/mpe-spread-random-*"))
    assert len(trials) == 2
    scores = {}
    for d in trials:  # each trial ran once: one row per iteration, no repeats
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
    assert f"experiments report {uri}`" in md  # the commands name the bucket
    from plcql_ray.experiments.report import dataset_digest

    digests = dataset_digest(spread_dataset), dataset_digest(spread_dataset, "content_sha256")
    assert all(d and len(d) == 64 for d in digests)
    assert f"`{digests[0]}` | `{digests[1]}` |" in md  # both digests in the datasets table
    assert (out / "curves_mpe-spread_random.png").stat().st_size > 10_000

    # --resume on a finished grid reruns nothing, and starts no Ray to find that out
    before = {d.name: (d / "result.json").read_text() for d in trials}
    s3.delete_object(Bucket="plcql", Key="grids/smoke/results.csv")
    p = _run(["run", str(f), "--output", uri, "--resume"], env, cwd=work)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "all 2 trials finished; nothing to resume" in p.stdout
    assert "Started a local Ray" not in p.stdout + p.stderr
    again = tmp_path / "again"
    storage.download_dir(uri, again)
    assert {
        d.name: (again / d.relative_to(out) / "result.json").read_text() for d in trials
    } == before
    assert (again / "results.csv").exists()  # the report is rewritten all the same
    # a new grid into the used prefix is refused, as a non-empty directory is
    p = _run(["run", str(f), "--output", uri], env, cwd=work)
    assert p.returncode == 2 and "exists and is not empty" in p.stderr

    # a file whose settings changed does not resume into the old grid
    spec["training"]["ensemble_size"] = 3
    f.write_text(yaml.safe_dump(spec))
    p = _run(["run", str(f), "--output", uri, "--resume"], env, cwd=work)
    assert p.returncode == 2 and "experiment file changed" in p.stderr

    # report alone, from the bucket with no staging copy, rewrites the table there and
    # publishes it for the docs
    s3.delete_object(Bucket="plcql", Key="grids/smoke/results.csv")
    shutil.rmtree(tmp_path / "cache" / "staging")
    docs = tmp_path / "docs"
    p = _run(["report", uri, "--publish", str(docs)], env, cwd=work)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "results.csv" in s3_keys(s3, "grids/smoke/")
    pub = (docs / "smoke.md").read_text()
    assert "(smoke/curves_mpe-spread_random.png)" in pub and "do not edit" in pub
    assert (docs / "smoke" / "curves_mpe-spread_random.png").exists()
    assert list(work.iterdir()) == []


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
def test_a_trial_killed_mid_training_is_retried_from_its_checkpoint(tmp_path, spread_dataset):
    import signal
    import time

    trial = yaml.safe_load((ROOT / "experiments" / "smoke.yaml").read_text())["trial"]
    _, f, env = _smoke_file(
        tmp_path,
        spread_dataset,
        name="retry",
        variants={"plcql": {"variant": "plcql"}},
        trial={**trial, "num_updates": 200, "eval_every": 20},
    )  # 10 its
    out = tmp_path / "out"
    p = subprocess.Popen(
        [sys.executable, "-m", "plcql_ray.experiments", "run", str(f), "--output", str(out)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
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
    resumed = [
        r for r in rows if r.get("iterations_since_restore") == 1 and r["training_iteration"] > 1
    ]
    assert resumed, "the trial was rerun from scratch instead of from its checkpoint"
    assert rows[-1]["learners"]["default_policy"]["num_updates"] == 200
    with open(out / "results.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 1 and table[0]["seeds_done"] == "1" and table[0]["status"] == "done"
