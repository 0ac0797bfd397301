"""Object storage through a real S3 API: moto's server on 127.0.0.1.

A dataset is built there, validated, trained on with 2 learners writing the run's
outputs there, resumed from there, and a missing bucket or key is refused clearly."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from plcql_ray import storage
from tests.conftest import s3_keys as _keys

ROOT = Path(__file__).parents[1]


def test_upload_sync_download_round_trip_keeps_markers_last(s3, tmp_path, monkeypatch):
    local = tmp_path / "run"
    (local / "checkpoints" / "update_1").mkdir(parents=True)
    (local / "checkpoints" / "update_1" / "w.bin").write_bytes(b"x" * 10)
    (local / "checkpoints" / "update_1" / ".complete").write_text("{}")
    (local / "metrics.jsonl").write_text("a\n")
    order = []
    real = storage._upload
    monkeypatch.setattr(
        storage, "_upload", lambda fs, lo, rel, root: (order.append(rel), real(fs, lo, rel, root))
    )
    assert storage.sync_up(local, "s3://plcql/u/run") == 3
    assert order[-1] == "checkpoints/update_1/.complete"  # the marker after its files
    assert _keys(s3, "u/run/") == [
        "checkpoints/update_1/.complete",
        "checkpoints/update_1/w.bin",
        "metrics.jsonl",
    ]
    # unchanged files are not sent again; grown or rewritten ones are; pruned ones go
    order.clear()
    (local / "metrics.jsonl").write_text("a\nb\n")
    (local / "checkpoints" / "update_2").mkdir()
    (local / "checkpoints" / "update_2" / "w.bin").write_bytes(b"y" * 10)
    (local / "checkpoints" / "update_2" / ".complete").write_text("{}")
    import shutil

    shutil.rmtree(local / "checkpoints" / "update_1")
    assert storage.sync_up(local, "s3://plcql/u/run") == 3
    assert sorted(order) == [
        "checkpoints/update_2/.complete",
        "checkpoints/update_2/w.bin",
        "metrics.jsonl",
    ]
    assert _keys(s3, "u/run/") == [
        "checkpoints/update_2/.complete",
        "checkpoints/update_2/w.bin",
        "metrics.jsonl",
    ]
    back = tmp_path / "back"
    assert storage.download_dir("s3://plcql/u/run", back) == 3
    assert (back / "metrics.jsonl").read_text() == "a\nb\n"
    assert (back / "checkpoints" / "update_2" / "w.bin").read_bytes() == b"y" * 10


def test_a_failed_upload_leaves_nothing_behind(s3, tmp_path, monkeypatch):
    local = tmp_path / "ds"
    local.mkdir()
    for name in ("part-00000.parquet", "part-00001.parquet", "card.json"):
        (local / name).write_text(name)
    real, sent = storage._upload, []

    def flaky(fs, lo, rel, root):
        if len(sent) == 2:
            raise OSError("connection reset")
        sent.append(rel)
        real(fs, lo, rel, root)

    monkeypatch.setattr(storage, "_upload", flaky)
    with pytest.raises(storage.StorageError, match=r"s3://plcql/f/ds/card.json: upload failed"):
        storage.upload_dir(local, "s3://plcql/f/ds")
    assert sent == ["part-00000.parquet", "part-00001.parquet"]  # the card would be last
    assert _keys(s3, "f/ds/") == []


def test_missing_bucket_and_key_are_named(s3):
    with pytest.raises(storage.StorageError, match="bucket 'nobucket' does not exist"):
        storage.require_bucket("s3://nobucket/x")
    with pytest.raises(storage.StorageError, match="the bucket exists; the key does not"):
        storage.require_file("s3://plcql/none/card.json")


def _py(*args, timeout=600):
    env = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1", "TQDM_DISABLE": "1"}
    env.pop("RAY_ADDRESS", None)
    return subprocess.run(
        [sys.executable, "-m", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


SMALL = [
    "--set",
    "critic_hidden=[16,16]",
    "--set",
    "actor_hidden=[16]",
    "--set",
    "par_hidden=[16]",
    "--set",
    "ensemble_size=2",
    "--batch-size",
    "64",
    "--set",
    "compile=false",
    "--set",
    "penalty_precision=float32",
    "--eval-episodes",
    "2",
    "--eval-workers",
    "1",
    "--updates-per-iteration",
    "10",
    "--eval-every",
    "20",
    "--checkpoint-every",
    "10",
    "--quiet",
]


@pytest.mark.slow  # two learners and a resume against the S3 server, ~2 min: make test-all
@pytest.mark.ray
@pytest.mark.timeout(900)
def test_build_train_with_two_learners_and_resume_on_s3(s3, monkeypatch, tmp_path):
    monkeypatch.setenv("PLCQL_RAY_CACHE", str(tmp_path / "cache"))  # the staging copies
    ds = "s3://plcql/datasets/spread-random"
    r = _py(
        "plcql_ray.data",
        "collect",
        "--task",
        "mpe/spread",
        "--quality",
        "random",
        "--transitions",
        "600",
        "--out",
        ds,
        "--quiet",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    keys = _keys(s3, "datasets/spread-random/")
    assert "card.json" in keys and any(k.endswith(".parquet") for k in keys)
    assert not list(Path(tmp_path).glob("plcql-upload-*"))
    r = _py("plcql_ray.data", "validate", ds)
    assert r.returncode == 0 and "OK (" in r.stdout, r.stderr[-2000:]
    # the same location again is refused, as a local directory would be
    r = _py(
        "plcql_ray.data",
        "collect",
        "--task",
        "mpe/spread",
        "--quality",
        "random",
        "--transitions",
        "100",
        "--out",
        ds,
        "--quiet",
    )
    assert r.returncode == 2 and "exists and is not empty" in r.stderr

    out = "s3://plcql/runs/r1"
    r = _py(
        "plcql_ray.train",
        "--dataset",
        ds,
        "--num-learners",
        "2",
        "--num-updates",
        "20",
        "--output",
        out,
        *SMALL,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"outputs: {out}" in r.stdout
    keys = _keys(s3, "runs/r1/")
    for k in (
        "result.json",
        "metrics.jsonl",
        "metrics.csv",
        "curves.png",
        "run.json",
        "checkpoints/update_00000020/.complete",
    ):
        assert k in keys, k
    res = json.loads(s3.get_object(Bucket="plcql", Key="runs/r1/result.json")["Body"].read())
    assert res["updates"] == 20 and res["num_learners"] == 2 and res["dataset"] == ds

    # resume from the bucket alone: the local staging copy is gone
    import shutil

    shutil.rmtree(storage.staging_dir(out))
    r = _py(
        "plcql_ray.train",
        "--dataset",
        ds,
        "--num-learners",
        "2",
        "--num-updates",
        "30",
        "--output",
        out,
        "--resume",
        *SMALL,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "at update 20" in r.stdout
    body = s3.get_object(Bucket="plcql", Key="runs/r1/metrics.jsonl")["Body"].read().decode()
    assert [json.loads(x)["num_updates"] for x in body.splitlines()] == [10, 20, 30]
    # a new run into a used prefix is refused, as a non-empty local directory is
    r = _py("plcql_ray.train", "--dataset", ds, "--num-updates", "10", "--output", out, *SMALL)
    assert r.returncode == 2 and "exists and is not empty" in r.stderr


@pytest.mark.parametrize(
    "args,msg",
    [
        (["plcql_ray.train", "--dataset", "s3://nobucket/ds"], "bucket 'nobucket' does not exist"),
        (
            ["plcql_ray.train", "--dataset", "s3://plcql/no/such/ds"],
            "s3://plcql/no/such/ds/card.json: no such dataset card",
        ),
        (
            [
                "plcql_ray.data",
                "collect",
                "--task",
                "mpe/spread",
                "--quality",
                "random",
                "--transitions",
                "100",
                "--out",
                "s3://nobucket/ds",
            ],
            "bucket 'nobucket' does not exist",
        ),
        (["plcql_ray.data", "validate", "s3://plcql/no/such/ds"], "no such dataset card"),
    ],
)
def test_bad_remote_locations_fail_fast_with_one_line(s3, args, msg, capsys):
    # in this process (each entry point's own subprocess start-up is tested elsewhere)
    import importlib

    module = "plcql_ray.data.__main__" if args[0] == "plcql_ray.data" else args[0]
    rc = importlib.import_module(module).main(args[1:])
    stderr = capsys.readouterr().err
    assert rc == 2, stderr[-2000:]
    err = stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and msg in err[0], stderr[-2000:]


def _upload_damaged(tmp_path, name: str, hurt) -> str:
    """A small dataset with one kind of damage, uploaded whole to s3://plcql/bad/NAME."""
    from tests import damage
    from tests.conftest import write_synthetic

    local = tmp_path / name
    write_synthetic(local, episodes=8, T=5, shard_rows=10)
    damage.copy_damaged(local, tmp_path / f"{name}-hurt", hurt)
    uri = f"s3://plcql/bad/{name}"
    storage.upload_dir(tmp_path / f"{name}-hurt", uri)
    return uri


def _damages():
    from tests import damage

    return [
        (damage.same_size_edit, r"part-00001\.parquet: sha256: expected .*contents changed"),
        (damage.truncated, r"part-00001\.parquet: size: expected \d+ bytes, found \d+"),
        (damage.missing, r"part-00001\.parquet: missing: listed in card\.json"),
        (damage.extra, r"part-00099\.parquet: extra shard"),
        (damage.newer_format, r"field 'format_version': expected 1, found 2"),
    ]


@pytest.mark.parametrize("case", range(5))
def test_train_verifies_a_dataset_on_s3_before_anything_starts(s3, tmp_path, case, capsys):
    import re

    import ray

    from plcql_ray import train

    hurt, pattern = _damages()[case]
    uri = _upload_damaged(tmp_path, hurt.__name__, hurt)
    out = tmp_path / "run"
    assert train.main(["--dataset", uri, "--output", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "Traceback" not in err, err
    assert re.search(pattern, err) and uri in err, err
    assert not out.exists() and not ray.is_initialized()


def test_a_grid_on_s3_checks_its_datasets_rows_once_before_any_trial(s3, tmp_path, capsys):
    import yaml

    from plcql_ray.data.collect import collect
    from plcql_ray.experiments.__main__ import main
    from tests import damage

    local = tmp_path / "spread"
    collect("mpe/spread", "random", 400, local, seed=0, shard_rows=100, progress=False)
    damage.nan_reward(local, row=3)
    storage.upload_dir(local, "s3://plcql/bad/spread-nan")
    spec = yaml.safe_load((ROOT / "experiments" / "smoke.yaml").read_text())
    for t in spec["tasks"]:
        t["dataset"] = "s3://plcql/bad/spread-nan"
    f = tmp_path / "grid.yaml"
    f.write_text(yaml.safe_dump(spec))
    assert main(["run", str(f), "--output", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(
        "error: s3://plcql/bad/spread-nan/part-00001.parquet: column 'reward': NaN or inf at row 3"
    ), err
    assert not (tmp_path / "out" / "smoke").exists()


@pytest.mark.parametrize(
    "args",
    [
        ["plcql_ray.train", "--dataset", "{ds}", "--quiet"],
        ["plcql_ray.tune", str(ROOT / "tune_configs" / "smoke.yaml"), "--verify", "none"],
        [
            "plcql_ray.experiments",
            "run",
            str(ROOT / "experiments" / "smoke.yaml"),
            "--verify",
            "none",
        ],
    ],
)
def test_results_location_from_the_environment_is_every_commands_default(
    s3, args, monkeypatch, capsys, synthetic_dataset
):
    """$PLCQL_RAY_RESULTS as a URI is where train, tune and experiments write when no
    --output is given: a missing bucket there is refused before anything runs."""
    import importlib

    import ray

    monkeypatch.setenv("PLCQL_RAY_RESULTS", "s3://nobucket/results")
    module = {"plcql_ray.experiments": "plcql_ray.experiments.__main__"}.get(args[0], args[0])
    if args[0] == "plcql_ray.tune":  # no dataset build: the smoke sweep's task as a file
        monkeypatch.setattr(
            "plcql_ray.tune.task_dataset", lambda sweep, entry: str(synthetic_dataset[0])
        )
    if args[0] == "plcql_ray.experiments":
        monkeypatch.setattr(
            "plcql_ray.data.cache.ensure_dataset", lambda *a, **k: synthetic_dataset[0]
        )
    argv = [a.replace("{ds}", str(synthetic_dataset[0])) for a in args[1:]]
    rc = importlib.import_module(module).main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err[-2000:]
    assert "s3://nobucket/results" in err and "bucket 'nobucket' does not exist" in err, err
    assert not ray.is_initialized()
