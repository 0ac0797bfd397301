"""`python -m plcql_ray.train` end to end, and its fail-fast input checks."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from plcql_ray.envs import get_task

ROOT = Path(__file__).parents[2]
pytestmark = [pytest.mark.ray, pytest.mark.timeout(900)]


def _run(*args, env_extra=None, timeout=600):
    import os

    env = {
        **os.environ,
        "RAY_DATA_DISABLE_PROGRESS_BARS": "1",
        "TQDM_DISABLE": "1",
        **(env_extra or {}),
    }
    env.pop("RAY_ADDRESS", None)
    return subprocess.run(
        [sys.executable, "-m", "plcql_ray.train", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


SMALL = [
    "--set",
    "critic_hidden=[32,32]",
    "--set",
    "ensemble_size=4",
    "--batch-size",
    "64",
    "--set",
    "compile=false",
    "--set",
    "penalty_precision=float32",
    "--eval-episodes",
    "4",
    "--eval-workers",
    "2",
    "--updates-per-iteration",
    "10",
    "--quiet",
]


def _tracking_env(tmp_path):
    """MLflow in a SQLite store under tmp_path (its artifacts there too), W&B offline."""
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    MlflowClient(uri).create_experiment(
        "plcql_ray", artifact_location=(tmp_path / "mlruns").as_uri()
    )
    return uri, {
        "MLFLOW_TRACKING_URI": uri,
        "WANDB_MODE": "offline",
        "WANDB_DIR": str(tmp_path / "wandb"),
        "WANDB_SILENT": "true",
    }


def test_cli_writes_every_output_and_resumes(spread_dataset, tmp_path):
    """Every output, and the same run in MLflow and W&B (offline), continued by --resume."""
    from tests.tracked import mlflow_runs, wandb_offline_runs

    out = tmp_path / "run"
    uri, env = _tracking_env(tmp_path)
    track = ["--track", "mlflow", "--track", "wandb"]
    # --resume-or-start on an empty --output: a fresh run (plain --resume would refuse)
    r = _run(
        "--dataset",
        str(spread_dataset),
        "--num-updates",
        "20",
        "--eval-every",
        "10",
        "--checkpoint-every",
        "10",
        "--output",
        str(out),
        "--resume-or-start",
        *SMALL,
        *track,
        env_extra=env,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"outputs: {out.resolve()}" in r.stdout
    assert "no checkpoint to resume from; starting fresh" in r.stdout
    assert "dataset verified: full (1 shards" in r.stdout
    res = json.loads((out / "result.json").read_text())
    assert res["dataset_verification"]["mode"] == "full"
    assert res["dataset_verification"]["bytes"] == sum(
        p.stat().st_size for p in Path(spread_dataset).glob("*.parquet")
    )
    res = json.loads((out / "result.json").read_text())
    for key in (
        "score_mean",
        "score_std",
        "return_mean",
        "updates",
        "wall_time_s",
        "updates_per_s",
        "config",
        "dataset_return_mean",
        "final_evaluation",
    ):
        assert key in res, key
    assert res["updates"] == 20 and res["config"]["training"]["ensemble_size"] == 4
    if res["score_mean"] is not None:  # normalised with the shipped expert/random references
        lo = res["reference_returns"]["random"]
        assert lo == get_task("mpe/spread").spec.reference_returns["random"]  # the registry's
        assert res["score_mean"] == pytest.approx(
            100 * (res["return_mean"] - lo) / (res["reference_returns"]["expert"] - lo)
        )
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r_["num_updates"] for r_ in rows] == [10, 20]
    assert all("losses/critic_td" in r_ and "par/expected_k" in r_ for r_ in rows)
    assert (out / "metrics.csv").read_text().count("\n") == 3
    assert (out / "curves.png").stat().st_size > 1000
    assert any((out / "tb").iterdir())
    cks = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert cks == ["update_00000010", "update_00000020"]
    # resume continues from the last checkpoint to the new budget
    (ml,) = mlflow_runs(uri)
    assert ml["name"] == "run" and ml["status"] == "FINISHED"
    assert ml["params"]["training.ensemble_size"] == "4"  # the resolved configuration
    assert ml["params"]["training.variant"] == "plcql" and ml["params"]["seed"] == "0"
    assert ml["metrics"]["eval/return_mean"] == {
        r_["num_updates"]: pytest.approx(r_["eval/return_mean"]) for r_ in rows
    }
    assert set(ml["metrics"]["losses/critic_td"]) == {10, 20}
    assert sorted(ml["artifacts"]) == ["curves.png", "metrics.csv", "result.json"]
    (wb,) = wandb_offline_runs(tmp_path / "wandb")
    assert wb["name"] == "run" and wb["exit"] == 0
    assert wb["config"]["training"]["ensemble_size"] == 4
    assert [h["_step"] for h in wb["history"]] == [10, 20]
    assert [h["eval/return_mean"] for h in wb["history"]] == pytest.approx(
        [r_["eval/return_mean"] for r_ in rows]
    )
    assert {"curves.png", "result.json", "metrics.csv"} <= set(wb["files"])
    # resume continues from the last checkpoint to the new budget, in the same tracked runs
    r2 = _run(
        "--dataset",
        str(spread_dataset),
        "--num-updates",
        "30",
        "--eval-every",
        "10",
        "--checkpoint-every",
        "10",
        "--output",
        str(out),
        "--resume",
        *SMALL,
        *track,
        env_extra=env,
    )
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert "resumed from" in r2.stdout and "at update 20" in r2.stdout
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r_["num_updates"] for r_ in rows] == [10, 20, 30]
    assert json.loads((out / "result.json").read_text())["updates"] == 30
    (ml2,) = mlflow_runs(uri)
    assert ml2["id"] == ml["id"] and ml2["status"] == "FINISHED"
    assert set(ml2["metrics"]["losses/critic_td"]) == {10, 20, 30}
    assert ml2["metrics"]["eval/return_mean"][30] == pytest.approx(rows[-1]["eval/return_mean"])
    runs = wandb_offline_runs(tmp_path / "wandb")
    assert len(runs) == 2 and runs[1]["id"] == wb["id"]  # W&B: the same run id, resumed
    assert 30 in [h["_step"] for h in runs[1]["history"]]


def test_coverage_priced_reward_trains_and_checkpoints_its_optimiser(spread_dataset, tmp_path):
    """The coverage model's optimiser is registered with RLlib, so it is checkpointed with
    the others (resuming restores every registered optimiser by name, as the test above
    checks), and the run logs the targets' novelty. With scored agents (one run for the
    three checks): the PAR policy's network carries the n agent scores. And under AVX2
    limits, which imitate a CPU without native bf16, ``penalty_precision: auto`` must not
    pick bf16 and the run records why."""
    import pickle

    out = tmp_path / "run"
    r = _run(
        "--dataset",
        str(spread_dataset),
        "--num-updates",
        "20",
        "--set",
        "bandit_reward=coverage-priced",
        "--set",
        "par_warmup=10",
        "--set",
        "par_agents=scored",
        "--eval-every",
        "0",
        "--checkpoint-every",
        "20",
        "--output",
        str(out),
        *SMALL,
        "--set",
        "penalty_precision=auto",
        env_extra={"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"},
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "speed: penalty float32, eager" in r.stdout
    res = json.loads((out / "result.json").read_text())
    sp = res["speed"]
    assert sp["penalty_precision"] == "float32" and sp["compile"] is False
    assert sp["requested"] == {"penalty_precision": "auto", "compile": False}
    assert sp["hardware"]["capability"] == "AVX2" and not sp["hardware"]["native_bf16"]
    assert "float32" in sp["reason"] and sp["hardware"]["reason"] in sp["reason"]
    assert res["config"]["training"]["penalty_precision"] == "auto"  # what was asked
    state = pickle.loads(
        (
            out / "checkpoints" / "update_00000020" / "learner_group" / "learner" / "state.pkl"
        ).read_bytes()
    )
    assert any("coverage" in k for k in state["optimizer"])
    module = pickle.loads(
        (
            out
            / "checkpoints"
            / "update_00000020"
            / "learner_group"
            / "learner"
            / "rl_module"
            / "default_policy"
            / "module_state.pkl"
        ).read_bytes()
    )
    assert tuple(module["nets.par.policy.net.4.bias"].shape) == (6,)  # 3 k-logits, 3 scores
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r_["num_updates"] for r_ in rows] == [10, 20]
    assert all(r_["par/novelty"] > 0 for r_ in rows)
    assert all(r_["perf/penalty_bf16"] == 0.0 and r_["perf/compiled"] == 0.0 for r_ in rows)
    assert math.isfinite(rows[-1]["par/policy_loss"])  # PPO runs after the warm-up


BAD_INPUT = [
    (["--dataset", "/nonexistent/plcql-data"], "no such dataset directory"),
    (["--task", "mpe/nope"], "unknown task 'mpe/nope'"),
    (["--variant", "fixed-k", "--k", "9"], r"k: must be within 1..n \(n = 3\)"),
    (["--set", "temperature=0"], "temperature: must be > 0"),
    (
        ["--set", "alhpa=1"],
        r"training \(--set, --config\): unknown field\(s\) 'alhpa' \(did you mean 'alpha'\?\)",
    ),
]


def _bad_args(args, spread_dataset):
    if "--dataset" not in args:
        args = ["--dataset", str(spread_dataset), *args] if args[0] != "--task" else args
    return [*args, "--output", "/tmp/plcql-should-not-exist"]


@pytest.mark.parametrize("args,msg", BAD_INPUT)
def test_bad_input_fails_fast_before_ray(args, msg, spread_dataset, capsys):
    # in this process (the entry point itself is run as a subprocess below): the error is
    # one line naming the field, exit status 2, no Ray started, no output directory
    import ray

    from plcql_ray import train

    assert not ray.is_initialized()
    rc = train.main(_bad_args(args, spread_dataset))
    err = capsys.readouterr().err
    assert rc == 2
    assert msg.replace("\\", "") in err or __import__("re").search(msg, err), err
    assert not ray.is_initialized()
    assert not Path("/tmp/plcql-should-not-exist").exists()


def test_bad_input_through_the_entry_point_fails_fast(spread_dataset):
    args, msg = BAD_INPUT[2]
    t0 = time.time()
    r = _run(*_bad_args(args, spread_dataset), timeout=120)
    assert r.returncode == 2
    assert __import__("re").search(msg, r.stderr), r.stderr
    assert "Started a local Ray" not in r.stdout + r.stderr
    assert time.time() - t0 < 60
    assert not Path("/tmp/plcql-should-not-exist").exists()


def test_task_dataset_mismatch(tmp_path, spread_dataset, capsys):
    from plcql_ray import train

    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"task: mpe/spread-n4\ndataset: {spread_dataset}\n")
    assert train.main(["--config", str(cfg)]) == 2
    assert "does not match the dataset" in capsys.readouterr().err


def test_converted_smac_dataset_trains_without_an_env(tmp_path):
    """A converted SMAC file trains with no environment to evaluate in; the method is the
    iql baseline, whose value network steps inside the critic's loss through the PAR
    optimiser the RLlib learner registered."""
    from plcql_ray.data.convert import convert_cfcql_smac
    from tests.layouts import smac_file

    smac_file(
        tmp_path / "3m.h5",
        lengths=(5, 4, 5, 3, 5, 5, 4, 5),
        T1=6,
        n=3,
        terminated=(1, 0, 1, 1, 0, 1, 1, 0),
    )
    convert_cfcql_smac(tmp_path / "3m.h5", tmp_path / "data", task="smac/3m")
    out = tmp_path / "run"
    r = _run(
        "--dataset",
        str(tmp_path / "data"),
        "--num-updates",
        "10",
        "--output",
        str(out),
        "--variant",
        "iql",
        *SMALL,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "has no registered environment; training without evaluation" in r.stdout
    res = json.loads((out / "result.json").read_text())
    assert res["updates"] == 10 and res["return_mean"] is None
    rows = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    v_loss = [r["losses/penalty"] for r in rows]  # iql reports V's expectile loss there
    assert all(np.isfinite(v) and v > 0 for v in v_loss), v_loss
    assert res["config"]["training"]["tau"] == 0.005  # iql's own setting


def test_world_heterogeneous_actions_train_and_evaluate_against_fixed_opponents(tmp_path):
    """mpe/world: action sizes 9/5/5/5, the shipped good agents act in every evaluation."""
    from plcql_ray.data.collect import collect

    card = collect("mpe/world", "medium", 250, tmp_path / "data", progress=False)
    assert card.action_sizes == [9, 5, 5, 5]
    out = tmp_path / "run"
    r = _run(
        "--task",
        "mpe/world",
        "--dataset",
        str(tmp_path / "data"),
        "--num-updates",
        "10",
        "--output",
        str(out),
        *SMALL,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "result.json").read_text())
    assert res["updates"] == 10 and res["eval_episodes"] == 4
    # the score is on the task's shipped references (random and expert predators' returns)
    assert res["score_mean"] is not None and np.isfinite(res["score_mean"])


def test_dry_run_resolves_a_baselines_own_settings(spread_dataset):
    """ma-td3bc's published TD3+BC settings where the run leaves a field alone; a --set
    value wins."""
    r = _run(
        "--dataset",
        str(spread_dataset),
        "--variant",
        "ma-td3bc",
        "--set",
        "tau=0.02",
        "--dry-run",
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    import yaml

    t = yaml.safe_load(r.stdout)["training"]
    assert (t["policy_delay"], t["target_noise"], t["target_noise_clip"]) == (2, 0.2, 0.5)
    assert (t["max_grad_norm"], t["actor_reg"], t["tau"]) == (None, 0.0, 0.02)


def test_dry_run_prints_the_resolved_configuration_without_ray(spread_dataset):
    r = _run(
        "--dataset",
        str(spread_dataset),
        "--variant",
        "cfcql",
        "--dry-run",
        "--set",
        "bandit_reward=sign-aware",
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Started a local Ray" not in r.stdout + r.stderr
    import yaml

    d = yaml.safe_load(r.stdout)
    t = d["training"]
    assert t["policy_delay"] == 5 and t["max_grad_norm"] == 0.5
    assert t["input_norm"] == "dataset" and t["bandit_reward"] == "sign-aware"
    assert t["variant"] == "cfcql" and t["ensemble_size"] == 2  # variant default resolved
    assert t["reward_scale"] == 1.0 and t["state_source"] == "obs"
    assert d["run"]["task"] == "mpe/spread" and d["run"]["quality"] == "random"
    assert d["run"]["dataset"] == str(spread_dataset)
