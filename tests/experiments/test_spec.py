"""Experiment files: the cells they expand to, and clear errors naming file and key."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from plcql_ray.core.config import ConfigError
from plcql_ray.experiments.spec import PROTOCOLS, load_experiment

ROOT = Path(__file__).parents[2]


def test_shipped_files_expand_to_their_grids():
    abl = load_experiment(ROOT / "experiments" / "paper" / "ablation_spread.yaml")
    assert len(abl.cells) == 2 * 5 * 5
    assert len({c.name for c in abl.cells}) == len(abl.cells)
    by = {(c.task, c.label, c.seed): c for c in abl.cells}
    assert by[("mpe/spread", "fixed-k1", 0)].training["k"] == 1
    assert by[("mpe/spread-omar", "plcql-sign-aware", 4)].training["bandit_reward"] == "sign-aware"
    c = by[("mpe/spread", "plcql", 0)]
    small = PROTOCOLS["small"].settings("mpe/spread")
    assert c.trial["num_updates"] == small["num_updates"]
    assert c.trial["eval_episodes"] >= 100  # the protocol's floor on MPE
    assert c.trial["dataset_scale"] == "small"
    t2 = load_experiment(ROOT / "experiments" / "paper" / "table2_mpe.yaml")
    alpha = {(c.task, c.quality): c.training["alpha"] for c in t2.cells}
    assert alpha[("mpe/world-omar", "medium")] == 0.32
    assert alpha[("mpe/spread-omar", "medium")] == 5.0
    hc = load_experiment(ROOT / "experiments" / "paper" / "table2_halfcheetah.yaml")
    assert all(c.trial["eval_episodes"] >= 10 for c in hc.cells)
    assert load_experiment(ROOT / "experiments" / "smoke.yaml").cells[0].trial["num_updates"] == 60


def test_grid_is_seed_major():
    """Every (task, quality, variant) at seed 0 before any at seed 1: a grid stopped part
    way holds whole comparisons at the seeds it reached."""
    t2 = load_experiment(ROOT / "experiments" / "paper" / "table2_mpe.yaml")
    per_seed = len(t2.tasks) * len(t2.variants)
    seeds = [c.seed for c in t2.cells]
    assert seeds == sorted(seeds) and len(t2.cells) == per_seed * len(t2.seeds)
    first = t2.cells[:per_seed]
    assert {c.seed for c in first} == {t2.seeds[0]}
    assert len({(c.task, c.quality, c.label) for c in first}) == per_seed
    # within a seed: the file's task order, then its variants
    assert [(c.task, c.quality) for c in first[: len(t2.variants)]] == [t2.tasks[0]] * len(
        t2.variants
    )
    assert [c.label for c in first[: len(t2.variants)]] == list(t2.variants)


@pytest.mark.parametrize(
    "path", sorted((ROOT / "experiments").rglob("*.yaml")), ids=lambda p: p.name
)
def test_every_shipped_file_loads(path):
    exp = load_experiment(path)
    assert exp.cells and len({c.name for c in exp.cells}) == len(exp.cells)


def test_only_selects_a_grids_cells_and_names_what_matches_nothing():
    from plcql_ray.experiments.spec import select_cells

    full = load_experiment(ROOT / "experiments" / "paper" / "table2_mpe.yaml")
    part = select_cells(full, "task=mpe/tag-omar|mpe/world-omar")
    want = [c for c in full.cells if c.task in ("mpe/tag-omar", "mpe/world-omar")]
    assert part.cells == want and len(want) == 2 * 4 * 3 * 5  # the order kept
    two = select_cells(full, "task=mpe/tag-omar, variant=plcql|cfcql ,seed=0|3")
    assert {(c.task, c.label, c.seed) for c in two.cells} == {
        ("mpe/tag-omar", v, s) for v in ("plcql", "cfcql") for s in (0, 3)
    }
    assert len(two.cells) == 4 * 2 * 2  # four qualities
    assert select_cells(full, None) is full
    with pytest.raises(
        ConfigError,
        match=r"variant=pclql matches no cell .*its variants: "
        r"cfcql, plcql, spacql",
    ):
        select_cells(full, "variant=pclql")
    with pytest.raises(ConfigError, match=r"term 'colour=red': expected KEY=VALUE"):
        select_cells(full, "colour=red")


def test_experiment_files_are_found_by_name_in_their_purpose_folders(monkeypatch):
    from plcql_ray.experiments.spec import find_experiment

    monkeypatch.chdir(ROOT)
    assert find_experiment("ablation_spread") == Path("experiments/paper/ablation_spread.yaml")
    assert find_experiment("budget_tag_omar_expert.yaml") == Path(
        "experiments/studies/budget_tag_omar_expert.yaml"
    )
    assert find_experiment("no_such_grid") == Path("no_such_grid")  # the loader names it
    with pytest.raises(ConfigError, match="no such experiment file"):
        load_experiment("no_such_grid")


def test_reports_publish_into_their_purpose_folder():
    from plcql_ray.experiments.report import purpose

    assert purpose("experiments/paper/table2_mpe.yaml") == "paper"
    assert purpose("/abs/experiments/studies/x.yaml") == "studies"
    assert purpose("experiments/smoke.yaml") is None


def test_paper_protocol_uses_cfcqls_budgets():
    p = PROTOCOLS["paper"]
    assert p.settings("mpe/spread")["num_updates"] == 10_000
    assert p.settings("mpe/tag")["num_updates"] == 10_000
    assert p.settings("mpe/world")["num_updates"] == 25_000
    assert p.settings("mamujoco/halfcheetah-2x3")["eval_episodes"] == 10
    assert p.settings("mpe/spread")["dataset_scale"] == "paper"


BASE = {
    "name": "t",
    "seeds": [0],
    "tasks": [{"task": "mpe/spread", "quality": "random"}],
    "variants": {"plcql": {"variant": "plcql"}},
}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"protocl": "small"}, r"unknown key\(s\) \['protocl'\]"),
        ({"protocol": "huge"}, r"protocol: expected one of"),
        ({"seeds": [0, 0]}, r"seeds: \[0, 0\] repeats a seed"),
        ({"seeds": "0"}, r"seeds: expected a non-empty list"),
        ({"seeds": {"chose": [0, 1]}}, r"seeds: a mapping needs 'confirm'"),
        ({"seeds": {"chose": [0], "confirm": [0, 1]}}, r"seed 0 is in both 'chose' and 'confirm'"),
        ({"seeds": {"confirm": [1], "chosen": [0]}}, r"found keys \['chosen', 'confirm'\]"),
        ({"tasks": [{"task": "mpe/nope", "quality": "random"}]}, r"tasks\[0\]\.task: unknown task"),
        ({"tasks": [{"task": "mpe/spread"}]}, r"tasks\[0\]: expected"),
        (
            {"variants": {"x": {"alhpa": 1}}},
            r"variants\.x: unknown field\(s\) 'alhpa' \(did you mean 'alpha'\?\)",
        ),
        ({"variants": {"x": {"variant": "fixed-k"}}}, r"variants\.x: .*k"),
        ({"training": {"temprature": 1}}, r"training: unknown field\(s\) 'temprature'"),
        ({"trial": {"num_update": 5}}, r"trial: unknown key"),
        ({"trial": {"num_updates": 100, "eval_every": 30}}, r"multiple of eval_every"),
        ({"trial": {"num_updates": 40, "eval_every": 20}}, r"fewer than last_evals"),
    ],
)
def test_bad_files_are_refused_with_the_key(tmp_path, change, message):
    f = tmp_path / "exp.yaml"
    f.write_text(yaml.safe_dump({**BASE, **change}))
    with pytest.raises(ConfigError, match=message) as e:
        load_experiment(f)
    assert str(f) in str(e.value)


def test_seeds_can_say_which_chose_a_setting_and_which_confirm_it(tmp_path):
    f = tmp_path / "exp.yaml"
    f.write_text(yaml.safe_dump({**BASE, "seeds": {"chose": [0, 1], "confirm": [10, 11]}}))
    exp = load_experiment(f)
    assert exp.seeds == [0, 1, 10, 11]
    assert exp.seed_roles == {0: "chose", 1: "chose", 10: "confirm", 11: "confirm"}
    assert [c.seed for c in exp.cells] == [0, 1, 10, 11]  # seed-major, as ever
    # a plain list: one set of seeds, no roles
    assert load_experiment(ROOT / "experiments" / "smoke.yaml").seed_roles == {}
