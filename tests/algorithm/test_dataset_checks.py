"""Training trusts nothing it reads: every way a dataset goes bad after it was written,
through the entry points (``train``, ``experiments run``). Verification failures end
before Ray starts; bad rows and unreadable shards are found as the learners load the
data, before the first update, and reported as the dataset's, in one line."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import yaml

from tests import damage
from tests.conftest import write_synthetic

ROOT = Path(__file__).parents[2]
TINY = [
    "--set",
    "critic_hidden=[16,16]",
    "--set",
    "actor_hidden=[16]",
    "--set",
    "par_hidden=[16]",
    "--set",
    "ensemble_size=2",
    "--batch-size",
    "16",
    "--set",
    "compile=false",
    "--set",
    "penalty_precision=float32",
    "--updates-per-iteration",
    "5",
    "--num-updates",
    "10",
    "--eval-workers",
    "1",
    "--quiet",
]


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A small dataset of a task with no environment (no evaluation: the checks only)."""
    path = tmp_path_factory.mktemp("clean") / "ds"
    write_synthetic(path, episodes=8, T=5, shard_rows=10)
    return path


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines and lines[0].startswith("error: "), err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    return "\n".join(lines)


VERIFY_CASES = [
    (damage.rewards_1000, r"part-00001\.parquet: size: expected \d+ bytes, found \d+"),
    (damage.same_size_edit, r"part-00001\.parquet: sha256: expected .* \(contents changed\)"),
    (damage.truncated, r"part-00001\.parquet: size: expected \d+ bytes, found \d+ \(trunc"),
    (damage.missing, r"part-00001\.parquet: missing: listed in card\.json"),
    (damage.extra, r"part-00099\.parquet: extra shard: on disk"),
    (damage.newer_format, r"field 'format_version': expected 1, found 2; written by a newer"),
]


@pytest.mark.parametrize("hurt,pattern", VERIFY_CASES, ids=lambda x: getattr(x, "__name__", ""))
def test_train_refuses_a_dataset_that_is_not_what_its_card_says(
    clean, tmp_path, hurt, pattern, capsys
):
    import ray

    from plcql_ray import train

    ds = damage.copy_damaged(clean, tmp_path / "ds", hurt)
    out = tmp_path / "run"
    assert train.main(["--dataset", str(ds), "--output", str(out), *TINY]) == 2
    err = _one_error_line(capsys.readouterr().err)
    assert re.search(pattern, err), err
    assert str(ds) in err
    assert not out.exists() and not ray.is_initialized()  # nothing started, nothing written


def test_resume_with_nothing_to_resume_is_refused_unless_asked_to_start(clean, tmp_path, capsys):
    from plcql_ray import train

    out = tmp_path / "never-ran"
    assert train.main(["--dataset", str(clean), "--output", str(out), "--resume", *TINY]) == 2
    err = _one_error_line(capsys.readouterr().err)
    assert "--resume: " in err and "holds no checkpoint to resume from" in err
    assert "--resume-or-start" in err and not out.exists()


@pytest.mark.ray
@pytest.mark.timeout(1800)
def test_bad_rows_and_unreadable_shards_stop_training_before_its_first_update(
    clean, tmp_path, capsys
):
    """In this process, one Ray instance for both cases: a NaN reward under checksums that
    match it (a converter's bug), and a truncated shard whose card was re-recorded, read
    with --verify none. Each stops as the learners load the rows: one error line naming
    the shard (and row), no traceback, no run directory left. (Out-of-bounds actions: the
    grid test below and the pre-learner's own test; --resume-or-start and the recorded
    verification: test_train_cli's first run.)"""
    import ray

    from plcql_ray import train

    cases = [
        (
            damage.nan_reward,
            [],
            r"part-00001\.parquet: column 'reward': NaN or inf at "
            r"row 3 \(episode \d+, t \d+\); the dataset is bad",
        ),
        (
            damage.truncated_checksummed,
            ["--verify", "none"],
            r"part-00001\.parquet: unreadable Parquet file in dataset .*magic bytes",
        ),
    ]
    try:
        for hurt, extra, pattern in cases:
            ds = damage.copy_damaged(clean, tmp_path / hurt.__name__, hurt)
            out = tmp_path / f"run-{hurt.__name__}"
            rc = train.main(["--dataset", str(ds), "--output", str(out), *extra, *TINY])
            err = capsys.readouterr().err
            errors = [
                ln
                for ln in err.splitlines()
                if ln.startswith("error") or " ERROR " in ln or "Error:" in ln
            ]
            assert rc == 2 and len(errors) == 1, err[-3000:]
            assert errors[0].startswith("error: ") and re.search(pattern, errors[0]), err
            assert "Traceback" not in err, err[-3000:]
            assert not out.exists()  # no checkpoint, no result, no half-made run directory
    finally:
        ray.shutdown()


def test_a_shard_with_other_columns_fails_verification_before_ray_starts(clean, tmp_path, capsys):
    """Checksums that match a shard whose columns are not the format's: verification reads
    each shard's footer schema, so train stops with exit 2 and one line for the shard."""
    import ray

    from plcql_ray import train

    ds = damage.copy_damaged(clean, tmp_path / "ds", damage.renamed_column)
    out = tmp_path / "run"
    assert train.main(["--dataset", str(ds), "--output", str(out), *TINY]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        err[0].startswith("error: ")
        and "dataset failed verification (full; 1 problem" in err[0]
        and len(err) == 2
    ), err
    assert (
        err[1]
        .strip()
        .startswith(
            f"{ds}/part-00001.parquet: columns: missing ['reward']; not in the format ['rewards']"
        )
    ), err
    assert "Traceback" not in "\n".join(err)
    assert not out.exists() and not ray.is_initialized()


@pytest.fixture(scope="module")
def spread(tmp_path_factory):
    """400 real mpe/spread transitions in 4 shards (a grid's cells need a real task)."""
    from plcql_ray.data.collect import collect

    path = tmp_path_factory.mktemp("spread") / "ds"
    collect("mpe/spread", "random", 400, path, seed=0, shard_rows=100, progress=False)
    return path


def _grid(tmp_path, dataset) -> Path:
    spec = yaml.safe_load((ROOT / "experiments" / "smoke.yaml").read_text())
    for t in spec["tasks"]:
        t["dataset"] = str(dataset)
    f = tmp_path / "grid.yaml"
    f.write_text(yaml.safe_dump(spec))
    return f


@pytest.mark.parametrize(
    "hurt,pattern",
    [
        (damage.truncated, r"part-00001\.parquet: size: expected"),
        (damage.extra, r"part-00099\.parquet: extra shard"),
        (damage.nan_reward, r"part-00001\.parquet: column 'reward': NaN or inf at row 3"),
        (damage.action_out_of_bounds, r"part-00001\.parquet: column 'actions': action outside"),
    ],
    ids=lambda x: getattr(x, "__name__", ""),
)
def test_a_grid_whose_dataset_fails_stops_before_any_trial(spread, tmp_path, hurt, pattern, capsys):
    import ray

    from plcql_ray.experiments.__main__ import main

    ds = damage.copy_damaged(spread, tmp_path / "ds", hurt)
    out = tmp_path / "out"
    assert main(["run", str(_grid(tmp_path, ds)), "--output", str(out)]) == 2
    err = _one_error_line(capsys.readouterr().err)
    assert re.search(pattern, err), err
    assert not ray.is_initialized() and not (out / "smoke").exists()


def test_grid_resume_with_no_grid_is_refused(spread, tmp_path, capsys):
    from plcql_ray.experiments.__main__ import main

    assert (
        main(["run", str(_grid(tmp_path, spread)), "--output", str(tmp_path / "o"), "--resume"])
        == 2
    )
    err = _one_error_line(capsys.readouterr().err)
    assert "holds no grid of smoke to resume" in err and "--resume-or-start" in err


@pytest.mark.ray
@pytest.mark.timeout(1800)
def test_a_grid_whose_every_trial_fails_exits_non_zero_naming_each(spread, tmp_path):
    """Data whose columns are not the format's, run with --verify none, so each trial fails
    as it reads (no retries): the command exits 1, names every failed trial with a
    one-line cause, and the report marks them failed."""
    import subprocess
    import sys

    ds = damage.copy_damaged(spread, tmp_path / "ds", damage.renamed_column)
    spec = yaml.safe_load(_grid(tmp_path, ds).read_text())
    spec["trial"]["max_failures"] = 0
    f = tmp_path / "failing.yaml"
    f.write_text(yaml.safe_dump(spec))
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "plcql_ray.experiments",
            "run",
            str(f),
            "--output",
            str(out),
            "--verify",
            "none",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=800,
    )
    assert p.returncode == 1, p.stdout[-3000:] + p.stderr[-3000:]
    tail = p.stderr[p.stderr.index("error: 2 trial(s) failed") :].splitlines()
    assert sorted(ln.split(":")[0].strip() for ln in tail[1:3]) == [
        "mpe-spread-random-cfcql-s0",
        "mpe-spread-random-plcql-s0",
    ]
    for ln in tail[1:3]:
        cause = ln.split(": ", 1)[1]
        assert cause and "\n" not in cause and "reward" in cause, tail
    md = (out / "results.md").read_text()
    assert "## Failed trials" in md and md.count("| mpe-spread-random-") == 2
    with open(out / "results.csv") as fh:
        import csv

        status = {r["variant"]: r["status"] for r in csv.DictReader(fh)}
    assert status == {"plcql": "failed", "cfcql": "failed"}, status


@pytest.mark.parametrize("command", ["train", "tune", "experiments"])
def test_an_output_that_is_a_file_is_one_line_and_exit_2(clean, spread, tmp_path, capsys, command):
    import ray

    taken = tmp_path / "notes.txt"
    taken.write_text("a user's file\n")
    if command == "train":
        from plcql_ray.train import main

        rc = main(["--dataset", str(clean), "--output", str(taken), *TINY])
    elif command == "tune":
        from plcql_ray.tune import main

        rc = main([str(ROOT / "tune_configs" / "smoke.yaml"), "--output", str(taken)])
    else:
        from plcql_ray.experiments.__main__ import main

        rc = main(["run", str(_grid(tmp_path, spread)), "--output", str(taken)])
    err = _one_error_line(capsys.readouterr().err)
    assert rc == 2 and f"--output {taken}: is a file, not a directory" in err, err
    assert taken.read_text() == "a user's file\n" and not ray.is_initialized()
