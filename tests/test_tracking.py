"""``--track``: parsing the setting, its errors, and one tracked run resumed (MLflow on a
SQLite store, W&B offline), without Ray."""

from __future__ import annotations

import importlib.util

import pytest

from plcql_ray.core.config import ConfigError
from plcql_ray.tracking import Tracking, flatten, numeric
from tests.tracked import mlflow_runs, wandb_offline_runs


@pytest.mark.parametrize(
    "value, backends",
    [
        (None, ()),
        ("", ()),
        ([], ()),
        ("mlflow", ("mlflow",)),
        ("mlflow, wandb", ("mlflow", "wandb")),
        (["wandb", "wandb"], ("wandb",)),
        ({"backends": ["mlflow"], "project": "p"}, ("mlflow",)),
    ],
)
def test_of_reads_names_lists_and_mappings(value, backends):
    t = Tracking.of(value)
    assert t.backends == backends
    assert bool(t) == bool(backends)


def test_of_names_the_field_and_what_it_expected():
    with pytest.raises(ConfigError, match=r"exp.yaml: track: unknown tracker\(s\) \['tb'\]"):
        Tracking.of("tb", "exp.yaml: track")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['where'\]"):
        Tracking.of({"backends": ["mlflow"], "where": "x"})
    with pytest.raises(ConfigError, match="expected a tracker name"):
        Tracking.of(3)


def test_command_line_replaces_the_files_values():
    f = Tracking.of({"backends": ["wandb"], "project": "file", "uri": "sqlite:///a.db"})
    assert f.override(None) == f
    t = f.override(["mlflow"], project="cli")
    assert t == Tracking(("mlflow",), "cli", "sqlite:///a.db")
    assert Tracking.of(t.to_dict()) == t
    assert Tracking().to_dict() is None


def test_missing_package_is_named_with_its_extra(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a)
    )
    Tracking.of("mlflow").check()
    with pytest.raises(ConfigError, match=r"pip install 'plcql_ray\[wandb\]'"):
        Tracking.of("mlflow,wandb").check()


def test_flatten_and_numeric_keep_only_finite_numbers():
    cfg = flatten({"a": {"b": 1, "c": {"d": "x"}}, "e": [1, 2]})
    assert cfg == {"a.b": 1, "a.c.d": "x", "e": [1, 2]}
    row = {"update": 3, "loss": {"q": 0.5, "pi": float("nan")}, "ok": True, "name": "s", "k": [1.0]}
    assert numeric(row) == {"update": 3.0, "loss/q": 0.5}


def test_a_resumed_run_continues_the_same_tracked_run(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.delenv("WANDB_DIR", raising=False)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    from mlflow.tracking import MlflowClient

    MlflowClient(uri).create_experiment("unit", artifact_location=str(tmp_path / "art"))
    t = Tracking(("mlflow", "wandb"), "unit", uri)
    out = tmp_path / "run"
    out.mkdir()
    run = t.start("r", {"training": {"alpha": 0.5}, "seed": 1}, out, group="g")
    run.log({"update": 1, "eval": {"score": 2.0}}, step=1)
    (out / "result.json").write_text("{}\n")
    run.files([out / "result.json", out / "absent.png"])
    run.finish("KILLED")
    again = t.start("r", {}, out, resume=True)
    again.log({"eval": {"score": 3.0}}, step=2)
    again.finish("FINISHED")

    [m] = mlflow_runs(uri, "unit")
    assert m["name"] == "r" and m["status"] == "FINISHED"
    assert m["params"]["training.alpha"] == "0.5" and m["params"]["seed"] == "1"
    assert m["metrics"]["eval/score"] == {1: 2.0, 2: 3.0}
    assert m["artifacts"] == ["result.json"]
    assert m["tags"]["plcql_ray.group"] == "g"
    runs = wandb_offline_runs(out / "wandb")
    assert len({r["id"] for r in runs}) == 1 and len(runs) == 2
    steps = sorted(h["_step"] for r in runs for h in r["history"])
    assert steps == [1, 2]
    assert runs[0]["config"]["training"]["alpha"] == 0.5
