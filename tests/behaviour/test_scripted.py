"""The scripted spread controller: its actions against the PD law computed by hand, its
qualities graded by gain, and datasets built from its bundle."""

from __future__ import annotations

import numpy as np
import pytest

from plcql_ray.behaviour.pipeline import train_behaviour
from plcql_ray.behaviour.scripted import ScriptedSettings, spread_controller
from plcql_ray.behaviour.settings import settings_for
from plcql_ray.behaviour.store import load_bundle
from plcql_ray.core.config import ConfigError
from plcql_ray.data import validate_dataset
from plcql_ray.data.collect import behaviour_plan, collect
from plcql_ray.data.reader import load_arrays
from plcql_ray.envs import get_task


def _push(f, bias):  # one pushing component: 0.5 (1 + tanh(f - bias))
    return 0.5 * (1.0 + np.tanh(f - bias))


def test_controller_is_the_pd_law_on_each_agents_own_landmark():
    task = get_task("mpe/spread-n6")
    st = ScriptedSettings()
    pol = spread_controller(task, 0.5, st)
    rng = np.random.default_rng(0)
    obs = rng.normal(scale=0.3, size=(6, task.spec.obs_sizes[0])).astype(np.float32)
    a = pol.mean_action(obs)
    for i in range(6):
        rel, vel = obs[i, 4 + 2 * i : 6 + 2 * i], obs[i, 0:2]
        f = 0.5 * (st.kp * rel - st.kd * vel)  # per axis (x, y)
        want = [
            _push(0.0, st.bias),
            _push(-f[0], st.bias),
            _push(f[0], st.bias),
            _push(-f[1], st.bias),
            _push(f[1], st.bias),
        ]
        np.testing.assert_allclose(a[i], want, rtol=1e-5, atol=1e-6)
    # agent i reads only its own landmark and velocity: other landmarks change nothing
    moved = obs.copy()
    moved[2, 4:6] += 1.0  # landmark 0 as seen by agent 2
    np.testing.assert_allclose(pol.mean_action(moved), a, atol=1e-7)
    # the net force points at the landmark (mpe2: x = right - left, y = up - down)
    still = np.zeros_like(obs)
    still[:, 4:16] = np.tile([0.4, -0.2], 6)  # every landmark at (+0.4, -0.2)
    b = pol.mean_action(still)
    assert (b[:, 2] - b[:, 1] > 0.4).all() and (b[:, 4] - b[:, 3] < -0.2).all()


def test_controller_on_omar_force_actions():
    """OMAR's 2-D force: tanh(gain (kp rel - kd vel)) per axis, no bias, in [-1, 1]."""
    task = get_task("mpe/spread-omar-n6")
    assert task.spec.n_agents == 6 and max(task.spec.action_sizes) == 2
    st = ScriptedSettings()
    pol = spread_controller(task, 0.5, st)
    rng = np.random.default_rng(1)
    obs = rng.normal(scale=0.3, size=(6, task.spec.obs_sizes[0])).astype(np.float32)
    a = pol.mean_action(obs)
    for i in range(6):
        rel, vel = obs[i, 4 + 2 * i : 6 + 2 * i], obs[i, 0:2]
        np.testing.assert_allclose(
            a[i], np.tanh(0.5 * (st.kp * rel - st.kd * vel)), rtol=1e-5, atol=1e-6
        )
    np.testing.assert_allclose(pol.mean_action(np.zeros_like(obs)), 0.0, atol=1e-7)


def test_controller_moves_omar_agents_onto_their_landmarks():
    """In the env (OMAR's physics): at gain 1 every agent ends near its own landmark, so
    the cover term is far above the uniform-random policy's."""
    from plcql_ray.behaviour.rollout import rollout_returns

    task = get_task("mpe/spread-omar-n6")
    pol = spread_controller(task, 1.0, ScriptedSettings(noise=0.0))
    scripted = rollout_returns(task, pol, 5, 0).mean()
    rand = rollout_returns(task, None, 5, 0).mean()
    assert scripted > rand + 100.0, (scripted, rand)


def test_only_continuous_spread_gets_the_controller():
    with pytest.raises(ConfigError, match="mpe/tag"):
        spread_controller(get_task("mpe/tag"), 1.0, ScriptedSettings())
    assert isinstance(settings_for("mpe/spread-n12"), ScriptedSettings)
    assert isinstance(settings_for("mpe/spread-n24"), ScriptedSettings)
    assert not isinstance(settings_for("mpe/spread-n6"), ScriptedSettings)
    assert isinstance(settings_for("mpe/spread-omar-n12"), ScriptedSettings)
    assert not isinstance(settings_for("mpe/spread-omar"), ScriptedSettings)


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("scripted")
    st = ScriptedSettings(
        reference_episodes=60,
        search_episodes=30,
        search_steps=5,
        start_steps=200,
        replay_levels=3,
        replay_steps=600,
    )
    train_behaviour("mpe/spread", d, st, log=lambda *a: None)  # dispatches on the settings
    return d


def test_bundle_grades_quality_by_gain(bundle_dir):
    m = load_bundle("mpe/spread", bundle_dir).meta
    refs = m["reference_returns"]
    assert m["scripted"] and m["expert"]["gain"] == 1.0
    # the controller is far above random on spread (about -29 against -75 measured)
    assert refs["expert"] > refs["random"] + 20.0
    assert 0.0 < m["medium"]["gain"] < 1.0
    assert 25.0 < m["medium"]["normalised"] < 75.0, m["medium"]
    sched = m["medium_replay"]["schedule"]
    assert [x["policy"] for x in sched] == ["random", "r0", "r1", "r2"]
    np.testing.assert_allclose(
        [x["gain"] for x in sched[1:]], m["medium"]["gain"] * np.array([1, 2, 3]) / 3
    )
    assert m["medium_replay"]["transitions"] == 200 + 3 * 200


def test_datasets_from_the_scripted_bundle(bundle_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("PLCQL_RAY_BEHAVIOUR_DIR", str(bundle_dir))
    task = get_task("mpe/spread")
    segs, desc, facts = behaviour_plan(task, "medium-replay", None)
    assert [n for _, n in segs] == [200, 200, 200, 200] and "scripted" in desc
    _, desc, _ = behaviour_plan(task, "expert", 100)
    assert desc.startswith("expert: the scripted controller at gain 1.000")
    card = collect("mpe/spread", "expert", 1000, tmp_path / "expert", seed=0, progress=False)
    validate_dataset(tmp_path / "expert")
    assert 1000 <= card.transitions < 1025
    arr = load_arrays(tmp_path / "expert", columns=["actions"])
    assert arr["actions"].min() >= 0.0 and arr["actions"].max() <= 1.0
    # the data's mean return is the bundle's expert reference, within noise
    ref = load_bundle("mpe/spread", bundle_dir).meta["expert"]
    assert abs(card.returns["mean"] - ref["return"]) < 3 * card.returns["std"] / np.sqrt(
        card.episodes
    ) + 3 * 10.0 / np.sqrt(ref["episodes"])
