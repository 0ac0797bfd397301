"""Sweep, training and experiment files by name: the current directory's folder first,
then the checkout's, then the installed package's copies (``plcql_ray/_files``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from plcql_ray import paths
from plcql_ray.core.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def installed(tmp_path, monkeypatch):
    """A package whose only copies are under _files (as in a wheel), run from elsewhere."""
    pkg = tmp_path / "site" / "plcql_ray"
    for rel in (
        "experiments/paper/ablation_x.yaml",
        "experiments/studies/ablation_x.yaml",
        "experiments/smoke.yaml",
        "tune_configs/smoke.yaml",
        "tune_configs/train_a.yaml",
        "tune_configs/defaults.yaml",
    ):
        f = pkg / "_files" / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(
            "tasks: [1]\n"
            if rel == "tune_configs/smoke.yaml"
            else "task: mpe/spread\n"
            if rel.endswith("train_a.yaml")
            else "{}\n"
        )
    monkeypatch.setattr(paths, "_PACKAGE", pkg)
    cwd = tmp_path / "work"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    return pkg / "_files"


def test_names_resolve_into_the_package(installed):
    assert paths.find_shipped("experiments", "smoke") == installed / "experiments/smoke.yaml"
    assert (
        paths.find_shipped("experiments", "paper/ablation_x")
        == installed / "experiments/paper/ablation_x.yaml"
    )
    assert (
        paths.find_shipped("experiments", "paper/ablation_x.yaml")
        == installed / "experiments/paper/ablation_x.yaml"
    )
    assert paths.find_shipped("configs", "smoke") == installed / "tune_configs/smoke.yaml"
    # not found: returned as given, for the caller's "no such file"
    assert paths.find_shipped("experiments", "nope") == Path("nope")


def test_a_bare_name_in_two_folders_asks_for_the_path(installed):
    with pytest.raises(ValueError, match="paper/ablation_x.yaml, studies/ablation_x.yaml"):
        paths.find_shipped("experiments", "ablation_x")


def test_the_users_own_folder_comes_first(installed):
    mine = Path("experiments/smoke.yaml")
    mine.parent.mkdir()
    mine.write_text("{}\n")
    assert paths.find_shipped("experiments", "smoke") == mine
    # a file path as given wins over any name
    Path("smoke").write_text("{}\n")
    assert paths.find_shipped("experiments", "smoke") == Path("smoke")


def test_names_listed_by_kind(installed):
    assert paths.shipped_names("experiments") == ["paper/ablation_x", "smoke", "studies/ablation_x"]
    assert paths.shipped_names("configs", sweeps=True) == ["smoke"]
    assert paths.shipped_names("configs", sweeps=False) == ["train_a"]
    assert paths.missing_shipped("configs", sweeps=True) == "no such sweep file; by name: smoke"


def test_checkout_files_are_found_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    from plcql_ray.experiments.spec import load_experiment
    from plcql_ray.train import build_parser, resolve_settings
    from plcql_ray.tune import load_sweep

    assert load_experiment("paper/ablation_spread").path == str(
        ROOT / "experiments/paper/ablation_spread.yaml"
    )
    assert load_sweep("smoke").name == "smoke"
    s = resolve_settings(build_parser().parse_args(["--config", "mpe_tag"]))
    assert s["task"] == "mpe/tag"
    with pytest.raises(ConfigError, match="a tune sweep .* plcql-tune smoke"):
        resolve_settings(build_parser().parse_args(["--config", "smoke"]))
    with pytest.raises(ConfigError, match="not a sweep; run it with plcql-train --config mpe_tag"):
        load_sweep("mpe_tag")
    with pytest.raises(ConfigError, match="no such experiment file; by name: .*paper/"):
        load_experiment("nope")
    assert list(tmp_path.iterdir()) == []
