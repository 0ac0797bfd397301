"""OG-MARL vaults in and out: vaults written by flashbax itself, converted, validated and
trained on; datasets exported and read back with flashbax's ``Vault``."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("flashbax")

from plcql_ray.core.batch import Batch  # noqa: E402
from plcql_ray.core.config import CoreConfig  # noqa: E402
from plcql_ray.core.spec import AgentSpec  # noqa: E402
from plcql_ray.core.update import PLCQLUpdater  # noqa: E402
from plcql_ray.data import DatasetError, validate_dataset  # noqa: E402
from plcql_ray.data.ogmarl import convert_og_marl, export_og_marl  # noqa: E402
from plcql_ray.data.reader import load_arrays, load_card  # noqa: E402
from plcql_ray.envs import get_task, is_registered  # noqa: E402
from tests.layouts import og_marl_vault  # noqa: E402

# a terminal at step 3 (episode 0..3), a time limit at step 8 (4..8), then 9..11 cut off
ENDS = [(3, "terminal"), (8, "truncation")]


def _train_a_few_updates(path) -> None:
    card = load_card(path)
    cfg = CoreConfig(ensemble_size=2, critic_hidden=(16,), actor_hidden=(16,))
    up = PLCQLUpdater(cfg, AgentSpec.from_card(card), seed=0)
    b = Batch.from_arrays(load_arrays(path))
    ms = [up.update(b).metrics() for _ in range(cfg.policy_delay)]  # one round
    assert all(m["losses/critic_td"] > 0 and np.isfinite(m["q/mean"]) for m in ms)
    assert any(np.isfinite(m["losses/actor"]) for m in ms)  # the delayed actor step ran


def test_continuous_vault_with_state_rows_boundaries_and_next(tmp_path):
    exp = og_marl_vault(tmp_path, "cont.vlt", "Good", ENDS, n=2, O=3, A=2, S=5)
    [(card, why)] = convert_og_marl(tmp_path / "cont.vlt", tmp_path / "data")
    assert why is not None and card.task == "external/og-marl-cont"
    validate_dataset(tmp_path / "data")
    a = load_arrays(tmp_path / "data")
    # kept steps: 0..3 (terminal kept), 4..7 (8 truncated: no next obs), 9..10 (11 cut off)
    kept = [0, 1, 2, 3, 4, 5, 6, 7, 9, 10]
    rows, nxt = [0, 1, 2, 4, 5, 6, 7, 8, 9], [1, 2, 3, 5, 6, 7, 8, 10, 11]  # all but terminal
    assert card.generator["og_marl"]["dropped_steps"] == 2 and card.transitions == 10
    np.testing.assert_array_equal(a["obs"], exp["observations"][kept])
    np.testing.assert_array_equal(a["next_obs"][rows], exp["observations"][nxt])
    np.testing.assert_array_equal(a["state"], exp["infos"]["state"][kept])
    np.testing.assert_array_equal(a["next_state"][rows], exp["infos"]["state"][nxt])
    np.testing.assert_array_equal(a["actions"], exp["actions"][kept])
    np.testing.assert_array_equal(a["agent_rewards"], exp["rewards"][kept])
    np.testing.assert_allclose(a["reward"], exp["rewards"][kept].sum(1), rtol=1e-6)
    assert a["terminated"].tolist() == [0, 0, 0, 1, 0, 0, 0, 0, 0, 0]
    assert a["truncated"].tolist() == [0, 0, 0, 0, 0, 0, 0, 1, 0, 1]
    assert a["episode_id"].tolist() == [0, 0, 0, 0, 1, 1, 1, 1, 2, 2]
    assert a["has_next_actions"].tolist() == [1, 1, 1, 0, 1, 1, 1, 0, 1, 0]
    np.testing.assert_array_equal(a["next_actions"][[0, 1, 2]], exp["actions"][[1, 2, 3]])
    assert card.episode_length == 5 and card.state == "infos.state of the vault"
    og = card.generator["og_marl"]
    assert og["uid"] == "Good" and og["metadata"]["environment"] == "cont.vlt"
    assert len(og["sha256"]) == 64 and og["fields"]["observations"] == [1, 12, 2, 3]
    _train_a_few_updates(tmp_path / "data")


def test_discrete_vault_without_state_legals_and_an_agents_own_terminal(tmp_path):
    exp = og_marl_vault(
        tmp_path, "disc.vlt", "Medium", ENDS, n=3, O=4, K=5, state=False, agent_terminal=(1, 0)
    )
    [(card, _)] = convert_og_marl(tmp_path / "disc.vlt", tmp_path / "data", uid="Medium")
    validate_dataset(tmp_path / "data")
    a = load_arrays(tmp_path / "data")
    kept = [0, 1, 2, 3, 4, 5, 6, 7, 9, 10]
    # agent 0's own terminal at step 1 ends nothing: only every agent's does
    assert a["terminated"].tolist() == [0, 0, 0, 1, 0, 0, 0, 0, 0, 0]
    assert card.num_actions == [5, 5, 5] and card.discrete
    np.testing.assert_array_equal(a["actions"], exp["actions"][kept])
    np.testing.assert_array_equal(a["legal_actions"], exp["infos"]["legals"][kept])
    np.testing.assert_array_equal(
        a["next_legal_actions"][[0, 1, 2, 7]], exp["infos"]["legals"][[1, 2, 3, 8]]
    )
    # no infos.state: the agents' observations concatenated
    np.testing.assert_array_equal(a["state"], exp["observations"][kept].reshape(10, 12))
    assert card.state == "concatenation of the agents' observations"
    _train_a_few_updates(tmp_path / "data")


def test_a_vault_of_a_task_here_is_linked_to_it_and_a_mismatch_trains_without_it(tmp_path):
    spec = get_task("mamujoco/halfcheetah-2x3").spec
    og_marl_vault(
        tmp_path,
        "2halfcheetah.vlt",
        "Good",
        ENDS,
        n=2,
        O=spec.obs_sizes[0],
        A=spec.action_sizes[0],
        S=spec.state_size,
    )
    [(card, why)] = convert_og_marl(tmp_path / "2halfcheetah.vlt", tmp_path / "hc")
    assert why is None and card.task == "mamujoco/halfcheetah-2x3" and is_registered(card.task)
    assert card.reference_returns["expert"] is not None
    a = load_arrays(tmp_path / "hc")
    # HalfCheetah's team reward: the shared reward, one copy (not the sum of the agents')
    np.testing.assert_array_equal(a["reward"], a["agent_rewards"][:, 0])
    # OG-MARL's simple_spread, but not in mpe/spread-omar's layout: converted unlinked
    og_marl_vault(tmp_path, "simple_spread.vlt", "Good", ENDS, n=3, O=5, A=2, S=15)
    [(card, why)] = convert_og_marl(tmp_path / "simple_spread.vlt", tmp_path / "sp")
    assert card.task == "external/og-marl-simple_spread" and not is_registered(card.task)
    assert "obs sizes [5, 5, 5], task has [18, 18, 18]" in why
    # the same with --task: an error naming the vault, nothing written
    with pytest.raises(DatasetError, match=r"simple_spread.vlt/Good: does not match task"):
        convert_og_marl(tmp_path / "simple_spread.vlt", tmp_path / "sp2", task="mpe/spread-omar")
    assert not (tmp_path / "sp2").exists()


@pytest.mark.parametrize("task", ["mpe/spread", "mpe/spread-discrete"])
def test_round_trip_ours_vault_ours_is_identical(tmp_path, task):
    from flashbax.vault import Vault

    from plcql_ray.data.collect import collect

    ours = collect(task, "random", 120, tmp_path / "ours", progress=False)
    dest = export_og_marl(tmp_path / "ours", tmp_path / "spread.vlt")
    assert dest.name == "random"
    # OG-MARL's own reader sees the layout it expects, with our values
    exp = Vault(vault_name="spread.vlt", rel_dir=str(tmp_path), vault_uid="random").read()
    exp = exp.experience
    a = load_arrays(tmp_path / "ours")
    np.testing.assert_array_equal(np.asarray(exp["observations"])[0], a["obs"])
    np.testing.assert_array_equal(np.asarray(exp["actions"])[0], a["actions"])
    np.testing.assert_array_equal(np.asarray(exp["rewards"])[0], a["agent_rewards"])
    np.testing.assert_array_equal(np.asarray(exp["terminals"])[0, :, 0], a["terminated"])
    np.testing.assert_array_equal(np.asarray(exp["truncations"])[0, :, 1], a["truncated"])
    np.testing.assert_array_equal(np.asarray(exp["infos"]["state"])[0], a["state"])
    if ours.discrete:
        np.testing.assert_array_equal(
            np.asarray(exp["infos"]["legals"])[0], a["legal_actions"].astype(bool)
        )
    [(back, why)] = convert_og_marl(tmp_path / "spread.vlt", tmp_path / "back")
    b = load_arrays(tmp_path / "back")
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    c1, c2 = load_card(tmp_path / "ours").to_dict(), load_card(tmp_path / "back").to_dict()
    assert [k for k in c1 if c1[k] != c2[k]] == ["generator", "shards"]
    assert [s["content_sha256"] for s in c1["shards"]] == [
        s["content_sha256"] for s in c2["shards"]
    ]
    assert c2["generator"]["og_marl"]["dropped_steps"] == 0


def test_bad_vaults_name_what_is_wrong_and_write_nothing(tmp_path, capsys):
    from plcql_ray.data.__main__ import main

    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="empty: not an OG-MARL vault"):
        convert_og_marl(tmp_path / "empty", tmp_path / "out")
    og_marl_vault(tmp_path, "v.vlt", "Good", ENDS)
    og_marl_vault(tmp_path, "v.vlt", "Poor", ENDS)
    with pytest.raises(DatasetError, match="no uid 'Replay'; the vault has Good, Poor"):
        convert_og_marl(tmp_path / "v.vlt", tmp_path / "out", uid="Replay")
    with pytest.raises(DatasetError, match="holds 2 datasets"):
        convert_og_marl(tmp_path / "v.vlt", tmp_path / "out")
    assert not (tmp_path / "out").exists()
    # a field OG-MARL's layout needs, missing
    meta = tmp_path / "v.vlt" / "Poor" / "metadata.json"
    meta.write_text(meta.read_text().replace('"truncations"', '"cut"'))
    with pytest.raises(DatasetError, match=r"no field\(s\) \['truncations'\]"):
        convert_og_marl(tmp_path / "v.vlt", tmp_path / "out", uid="all")
    assert not (tmp_path / "out").exists()  # 'all' checks every uid before writing one
    # the CLI: one line, exit 2; --uid all writes OUT/<uid>
    assert (
        main(
            [
                "convert",
                "--from",
                "og-marl",
                str(tmp_path / "v.vlt"),
                "--uid",
                "Replay",
                "--out",
                str(tmp_path / "out"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no uid 'Replay'" in err
    assert (
        main(
            [
                "convert",
                "--from",
                "og-marl",
                str(tmp_path / "v.vlt" / "Good"),
                "--out",
                str(tmp_path / "out"),
            ]
        )
        == 0
    )
    assert "it trains without evaluation" in capsys.readouterr().out
    validate_dataset(tmp_path / "out")
    assert (
        main(
            [
                "export",
                "--to",
                "og-marl",
                str(tmp_path / "out"),
                "--out",
                str(tmp_path / "v.vlt"),
                "--uid",
                "Good",
            ]
        )
        == 2
    )
    assert "Good: exists (pass --overwrite" in capsys.readouterr().err


def test_without_the_extra_one_line_names_the_install_command(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "flashbax.vault", None)  # import fails as if absent
    (tmp_path / "v.vlt" / "Good").mkdir(parents=True)
    (tmp_path / "v.vlt" / "Good" / "metadata.json").write_text(
        '{"structure_shape": {"observations": 0, "actions": 0, "rewards": 0, '
        '"terminals": 0, "truncations": 0}}'
    )
    with pytest.raises(DatasetError, match=r"need flashbax: pip install -e '\.\[og-marl\]'"):
        convert_og_marl(tmp_path / "v.vlt", tmp_path / "out")
    with pytest.raises(DatasetError, match=r"\[og-marl\]"):
        export_og_marl(tmp_path / "ds", tmp_path / "x.vlt")
    assert not (tmp_path / "out").exists()
