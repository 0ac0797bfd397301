"""tune_configs/: the defaults file agrees with the config class; every file loads."""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

import pytest
import yaml

from plcql_ray.core.config import CoreConfig
from plcql_ray.tune import load_sweep

CONFIGS = Path(__file__).parents[1] / "tune_configs"


def test_defaults_yaml_agrees_with_core_config_field_for_field():
    text = (CONFIGS / "defaults.yaml").read_text()
    training = yaml.safe_load(text)["training"]
    want = {f.name: getattr(CoreConfig(), f.name) for f in fields(CoreConfig)}
    assert list(training) == list(want)  # same fields, same order
    for k, v in want.items():
        got = training[k]
        assert (tuple(got) if isinstance(got, list) else got) == v, k
    # a comment on every key
    keyed = [ln for ln in text.splitlines() if re.match(r"^  \w+:", ln)]
    assert len(keyed) == len(want) and all("  # " in ln for ln in keyed)


@pytest.mark.parametrize("name", ["smoke.yaml", "paper_sweep.yaml"])
def test_sweep_files_load(name):
    sweep = load_sweep(CONFIGS / name)
    assert {"temperature", "alpha", "ensemble_size"} <= set(sweep.search)
    assert sweep.tasks and sweep.num_samples >= 4


@pytest.mark.parametrize(
    "name",
    [
        "mpe_spread.yaml",
        "mpe_tag.yaml",
        "mpe_world.yaml",
        "mamujoco_halfcheetah_2x3.yaml",
        "mamujoco_halfcheetah_6x1.yaml",
        "smax_2s3z.yaml",
        "smax_3s_vs_5z.yaml",
        "smax_5m_vs_6m.yaml",
        "smax_6h_vs_8z.yaml",
    ],
)
def test_task_files_hold_valid_fields(name):
    doc = yaml.safe_load((CONFIGS / name).read_text())
    from plcql_ray.train import RUN_KEYS

    assert set(doc) <= set(RUN_KEYS) and doc["task"]
    from plcql_ray.envs import is_registered

    assert is_registered(doc["task"]), doc["task"]  # a task of the registry, spelled right
    CoreConfig.from_dict(doc["training"]).validate()


def test_task_file_is_accepted_by_train():
    from plcql_ray.train import build_parser, resolve_settings

    s = resolve_settings(build_parser().parse_args(["--config", str(CONFIGS / "mpe_spread.yaml")]))
    assert s["task"] == "mpe/spread" and s["training"]["alpha"] == 0.5
    CoreConfig.from_dict(s["training"]).validate(3)


@pytest.mark.parametrize(
    "doc,msg",
    [
        ({"tasks": []}, "'tasks' must list at least one task"),
        (
            {
                "tasks": [{"task": "mpe/spread", "quality": "random"}],
                "search": {"alpha": {"type": "loguniform", "low": 0, "high": 1}},
            },
            "loguniform needs low > 0",
        ),
        (
            {
                "tasks": [{"task": "mpe/spread", "quality": "random"}],
                "search": {"alfa": {"type": "uniform", "low": 0, "high": 1}},
            },
            r"search: unknown field\(s\) 'alfa' \(did you mean 'alpha'\?\)",
        ),
        (
            {"tasks": [{"task": "mpe/spread", "quality": "random"}], "trail": {}},
            r"unknown key\(s\)",
        ),
    ],
)
def test_bad_sweep_files_fail_clearly(tmp_path, doc, msg):
    from plcql_ray.core.config import ConfigError

    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=msg):
        load_sweep(f)


def test_every_field_is_documented_and_the_page_is_current():
    """The field documentation comes from CoreConfig's source comments, one non-empty text
    per field, and docs/configuration.md is exactly what ``train --fields`` prints."""
    from plcql_ray.core.config import field_docs
    from plcql_ray.train import fields_page

    docs = field_docs()
    assert list(docs) == [f.name for f in fields(CoreConfig)]
    assert all(len(d) >= 5 and not d.startswith("---") for d in docs.values()), docs
    # a comment continued below its field, and a block above a field without one
    assert "coverage-priced" in docs["bandit_reward"] and "lcb_beta" in docs["bandit_reward"]
    assert docs["par_warmup"].startswith("updates before the PAR policy's first PPO step")
    assert "Bernoulli" not in docs["actor_bc"]
    page = (CONFIGS.parent / "docs" / "configuration.md").read_text()
    assert page == fields_page()


def test_plcql_config_training_takes_every_core_field_and_rejects_others():
    from plcql_ray.algorithm import PLCQLConfig
    from plcql_ray.core.config import ConfigError, field_docs

    values = {
        f.name: getattr(CoreConfig(alpha=0.5, implementation="plain"), f.name)
        for f in fields(CoreConfig)
    }
    cfg = PLCQLConfig().training(**values, train_batch_size_per_learner=32, updates_per_iteration=7)
    assert cfg.core_config().alpha == 0.5 and cfg.core_config().implementation == "plain"
    assert cfg.train_batch_size_per_learner == 32 and cfg.updates_per_iteration == 7
    assert all(f"    {name} (" in PLCQLConfig.training.__doc__ for name in field_docs())
    with pytest.raises(
        ConfigError,
        match=r"PLCQLConfig.training: unknown field\(s\) "
        r"'temprature' \(did you mean 'temperature'\?\)",
    ):
        PLCQLConfig().training(temprature=2.0)
