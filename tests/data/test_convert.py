"""Converters: small files in exactly the papers' layouts, converted rows checked by hand."""

from __future__ import annotations

import subprocess
import sys

import h5py
import numpy as np
import pytest

from plcql_ray.data import DatasetError, validate_dataset
from plcql_ray.data.convert import convert_cfcql_smac, convert_omar
from plcql_ray.data.reader import load_arrays
from tests.layouts import smac_file


def _omar_dir(
    tmp_path,
    obs_dims=(4, 4, 6),
    act_dim=2,
    lengths=(25, 25, 25),
    states=0,
    seed=0,
    name="omar",
    act_range=(-1, 1),
):
    """Per-agent OMAR arrays of consecutive episodes (next_obs[t] == obs[t+1] inside one)."""
    rng = np.random.default_rng(seed)
    d = tmp_path / name
    d.mkdir()
    n = len(obs_dims)
    eps = []
    for L in lengths:
        traj = [rng.normal(size=(L + 1, od)).astype(np.float32) for od in obs_dims]
        eps.append(traj)
    obs = [np.concatenate([e[i][:-1] for e in eps]) for i in range(n)]
    nobs = [np.concatenate([e[i][1:] for e in eps]) for i in range(n)]
    N = sum(lengths)
    acs = [rng.uniform(*act_range, size=(N, act_dim)).astype(np.float32) for _ in range(n)]
    rews = [rng.normal(size=N).astype(np.float32) for _ in range(n)]
    dones = [np.zeros(N, np.float32) for _ in range(n)]
    for i in range(n):
        np.save(d / f"obs_{i}.npy", obs[i])
        np.save(d / f"next_obs_{i}.npy", nobs[i])
        np.save(d / f"acs_{i}.npy", acs[i])
        np.save(d / f"rews_{i}.npy", rews[i])
        np.save(d / f"dones_{i}.npy", dones[i])
    st = None
    if states:
        st = rng.normal(size=(N + 1, states)).astype(np.float32)
        for i in range(n):
            np.save(d / f"states_{i}.npy", st[:-1])
            np.save(d / f"next_states_{i}.npy", st[1:])
    return d, dict(obs=obs, nobs=nobs, acs=acs, rews=rews, states=st)


def test_omar_mpe_rows_boundaries_and_next_actions(tmp_path):
    src, raw = _omar_dir(tmp_path)
    card = convert_omar(src, tmp_path / "out")
    validate_dataset(tmp_path / "out")
    assert card.task == "external/omar-omar" and card.n_agents == 3
    assert card.obs_sizes == [4, 4, 6] and card.action_sizes == [2, 2, 2]
    assert card.transitions == 75 and card.episodes == 3
    a = load_arrays(tmp_path / "out")
    np.testing.assert_array_equal(np.bincount(a["episode_id"]), [25, 25, 25])
    np.testing.assert_array_equal(a["t"][:26], [*range(25), 0])
    # padded obs: agent 0 has 4 dims, zeros beyond
    np.testing.assert_array_equal(a["obs"][:, 0, :4], raw["obs"][0])
    assert not a["obs"][:, 0, 4:].any()
    np.testing.assert_array_equal(a["obs"][:, 2], raw["obs"][2])
    np.testing.assert_array_equal(a["state"], np.concatenate(raw["obs"], axis=1))
    np.testing.assert_array_equal(a["next_state"], np.concatenate(raw["nobs"], axis=1))
    np.testing.assert_allclose(a["reward"], np.sum(raw["rews"], axis=0), rtol=1e-6)
    np.testing.assert_array_equal(a["agent_rewards"], np.stack(raw["rews"], 1))
    acts = np.stack(raw["acs"], axis=1)
    np.testing.assert_array_equal(a["actions"], acts)
    # a' is the next row's actions inside an episode, nothing across the boundary
    inside = np.ones(75, bool)
    inside[[24, 49, 74]] = False
    np.testing.assert_array_equal(a["has_next_actions"], inside)
    np.testing.assert_array_equal(a["next_actions"][inside], acts[1:][inside[:-1]])
    assert not a["next_actions"][~inside].any()
    assert a["truncated"][[24, 49, 74]].all() and a["truncated"].sum() == 3
    assert not a["terminated"].any()


def _set_dones(src, n, rows):
    for i in range(n):
        d = np.load(src / f"dones_{i}.npy")
        d[list(rows)] = 1.0
        np.save(src / f"dones_{i}.npy", d)


def test_omar_dones_at_the_time_limit_are_truncations(tmp_path):
    # OMAR's layout sets dones at the 25th MPE step too; a done before it is a termination
    src, _ = _omar_dir(tmp_path, lengths=(25, 10, 25))
    _set_dones(src, 3, [24, 34, 59])  # limit, early done, limit
    convert_omar(src, tmp_path / "out")
    a = load_arrays(tmp_path / "out")
    np.testing.assert_array_equal(np.flatnonzero(a["terminated"]), [34])
    np.testing.assert_array_equal(np.flatnonzero(a["truncated"]), [24, 59])


def test_omar_mamujoco_dones_at_step_1000_are_truncations(tmp_path):
    src, _ = _omar_dir(tmp_path, obs_dims=(3, 3), lengths=(1000, 1000), states=5)
    _set_dones(src, 2, [999, 1999])
    card = convert_omar(src, tmp_path / "out")
    a = load_arrays(tmp_path / "out")
    assert card.episode_length == 1000 and card.episodes == 2
    assert not a["terminated"].any()
    np.testing.assert_array_equal(np.flatnonzero(a["truncated"]), [999, 1999])


def test_omar_short_episode_found_by_continuity(tmp_path):
    src, _ = _omar_dir(tmp_path, lengths=(25, 10, 25))
    card = convert_omar(src, tmp_path / "out")
    a = load_arrays(tmp_path / "out", columns=["episode_id", "has_next_actions"])
    assert card.episodes == 3
    np.testing.assert_array_equal(np.bincount(a["episode_id"]), [25, 10, 25])


def test_omar_halfcheetah_states_and_shared_reward(tmp_path):
    src, raw = _omar_dir(tmp_path, obs_dims=(12, 12), act_dim=3, lengths=(20, 20), states=17)
    card = convert_omar(src, tmp_path / "out", episode_length=20)
    a = load_arrays(tmp_path / "out")
    assert card.state_size == 17 and card.episodes == 2
    np.testing.assert_array_equal(a["state"], raw["states"][:-1])
    np.testing.assert_array_equal(a["next_state"], raw["states"][1:])
    np.testing.assert_array_equal(a["reward"], raw["rews"][0])


def test_omar_errors_name_the_file(tmp_path):
    src, _ = _omar_dir(tmp_path)
    (src / "dones_1.npy").unlink()
    with pytest.raises(DatasetError, match=r"dones_1\.npy: missing"):
        convert_omar(src, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    np.save(src / "dones_1.npy", np.zeros(74))
    with pytest.raises(DatasetError, match=r"dones_1\.npy: 74 rows, obs_0\.npy has 75"):
        convert_omar(src, tmp_path / "out")


def test_omar_checked_against_registered_task(tmp_path):
    src, _ = _omar_dir(tmp_path)  # OMAR's MPE: 2-D actions, other obs sizes
    with pytest.raises(DatasetError, match=r"does not match task 'mpe/spread'.*obs sizes"):
        convert_omar(src, tmp_path / "out", task="mpe/spread")
    src2, _ = _omar_dir(tmp_path, obs_dims=(18, 18, 18), act_dim=5, name="spread")
    with pytest.raises(DatasetError, match=r"acs_0\.npy: actions in .* outside task 'mpe/spread'"):
        convert_omar(src2, tmp_path / "ok", task="mpe/spread")
    src2, _ = _omar_dir(
        tmp_path, obs_dims=(18, 18, 18), act_dim=5, name="spread01", act_range=(0, 1)
    )
    card = convert_omar(src2, tmp_path / "ok", task="mpe/spread")
    assert card.task == "mpe/spread" and card.reference_returns["random"] == pytest.approx(-74.868)
    assert card.generator["converted_from"] == "omar"


def test_cfcql_smac_rows_next_and_legal(tmp_path):
    raw = smac_file(tmp_path / "3m.h5")
    card = convert_cfcql_smac(tmp_path / "3m.h5", tmp_path / "out")
    validate_dataset(tmp_path / "out")
    assert card.task == "external/cfcql-smac-3m" and card.discrete
    assert card.num_actions == [4, 4] and card.transitions == 12 and card.episodes == 3
    a = load_arrays(tmp_path / "out")
    rows = [(e, t) for e, L in enumerate((5, 3, 4)) for t in range(L)]
    for r, (e, t) in enumerate(rows):
        np.testing.assert_array_equal(a["state"][r], raw["state"][e, t])
        np.testing.assert_array_equal(a["next_state"][r], raw["state"][e, t + 1])
        np.testing.assert_array_equal(a["next_obs"][r], raw["obs"][e, t + 1])
        np.testing.assert_array_equal(a["actions"][r], raw["actions"][e, t, :, 0])
        np.testing.assert_array_equal(a["legal_actions"][r], raw["avail_actions"][e, t])
        np.testing.assert_array_equal(a["next_legal_actions"][r], raw["avail_actions"][e, t + 1])
        assert a["reward"][r] == raw["reward"][e, t, 0]
    last = [4, 7, 11]
    np.testing.assert_array_equal(np.flatnonzero(a["terminated"]), [4, 11])
    np.testing.assert_array_equal(np.flatnonzero(a["truncated"]), [7])
    np.testing.assert_array_equal(np.flatnonzero(~a["has_next_actions"]), last)
    np.testing.assert_array_equal(a["next_actions"][0], raw["actions"][0, 1, :, 0])


def test_cfcql_smac_bad_files(tmp_path):
    raw = smac_file(tmp_path / "a.h5")
    with h5py.File(tmp_path / "b.h5", "w") as f:
        for k, v in raw.items():
            if k != "avail_actions":
                f.create_dataset(k, data=v)
    with pytest.raises(DatasetError, match=r"b\.h5: missing key\(s\) \['avail_actions'\]"):
        convert_cfcql_smac(tmp_path / "b.h5", tmp_path / "out")
    raw["actions"][1, 0, 1, 0] = 3
    raw["avail_actions"][1, 0, 1, 3] = 0
    with h5py.File(tmp_path / "c.h5", "w") as f:
        for k, v in raw.items():
            f.create_dataset(k, data=v)
    with pytest.raises(DatasetError, match=r"episode 1 step 0 agent 1: action 3 is not in"):
        convert_cfcql_smac(tmp_path / "c.h5", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_convert_cli(tmp_path, capsys):
    smac_file(tmp_path / "m.h5")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "plcql_ray.data",
            "convert",
            "--from",
            "cfcql-smac",
            str(tmp_path / "m.h5"),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert "12 transitions, 3 episodes" in out.stdout
    from plcql_ray.data.__main__ import main  # the error path in-process (no start-up)

    assert (
        main(["convert", "--from", "omar", str(tmp_path / "nope"), "--out", str(tmp_path / "o2")])
        == 2
    )
    assert "nope: not a directory" in capsys.readouterr().err
