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


@pytest.mark.parametrize("name", ["mpe_spread.yaml", "mpe_tag.yaml", "mpe_world.yaml",
                                  "mamujoco_halfcheetah_2x3.yaml",
                                  "mamujoco_halfcheetah_6x1.yaml", "smax_2s3z.yaml",
                                  "smax_3s_vs_5z.yaml", "smax_5m_vs_6m.yaml",
                                  "smax_6h_vs_8z.yaml"])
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


@pytest.mark.parametrize("doc,msg", [
    ({"tasks": []}, "'tasks' must list at least one task"),
    ({"tasks": [{"task": "mpe/spread", "quality": "random"}],
      "search": {"alpha": {"type": "loguniform", "low": 0, "high": 1}}},
     "loguniform needs low > 0"),
    ({"tasks": [{"task": "mpe/spread", "quality": "random"}],
      "search": {"alfa": {"type": "uniform", "low": 0, "high": 1}}}, "'alfa' is not a PLCQL field"),
    ({"tasks": [{"task": "mpe/spread", "quality": "random"}], "trail": {}}, r"unknown key\(s\)"),
])
def test_bad_sweep_files_fail_clearly(tmp_path, doc, msg):
    from plcql_ray.core.config import ConfigError

    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=msg):
        load_sweep(f)
