"""train-behaviour end to end on the real mpe/spread env (short), then datasets from it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from plcql_ray.behaviour.pipeline import train_behaviour
from plcql_ray.behaviour.settings import settings_for
from plcql_ray.behaviour.store import load_bundle
from plcql_ray.core.spec import normalised_score as normalised
from plcql_ray.data import validate_dataset
from plcql_ray.data.collect import collect
from plcql_ray.data.reader import load_arrays
from plcql_ray.envs import get_task

RANDOM = get_task("mpe/spread").spec.reference_returns["random"]  # the registry's (1000 ep.)


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("behaviour")
    st = settings_for("mpe/spread")
    st.steps, st.start_steps, st.snapshots, st.final_eval_episodes = 6000, 1000, 8, 50
    train_behaviour("mpe/spread", d, st, progress=False, log=lambda *a: None)
    return d


@pytest.fixture
def use_bundle(bundle_dir, monkeypatch):
    monkeypatch.setenv("PLCQL_RAY_BEHAVIOUR_DIR", str(bundle_dir))
    return load_bundle("mpe/spread", bundle_dir)


def test_short_training_learns(use_bundle):
    m = use_bundle.meta
    assert m["reference_returns"]["random"] == pytest.approx(RANDOM)
    assert m["expert"]["return"] > RANDOM + 5.0, m["curve"]
    assert m["expert"]["episodes"] == 50
    assert m["medium"]["normalised"] == pytest.approx(
        normalised(m["medium"]["return"], RANDOM, m["expert"]["return"])
    )


def test_medium_replay_schedule_covers_training_until_medium(use_bundle):
    m, arrays = use_bundle.meta, use_bundle.arrays
    sched = m["medium_replay"]["schedule"]
    assert sched[0] == {"policy": "random", "steps": 1000}
    assert (
        sum(x["steps"] for x in sched) == m["medium"]["step"] == m["medium_replay"]["transitions"]
    )
    starts = [x["from_step"] for x in sched[1:]]
    assert starts == sorted(starts) and (not starts or starts[0] == 1000)
    for x in sched[1:]:
        assert f"{x['policy']}/layer0.weight" in arrays
    assert "expert/layer2.weight" in arrays and "medium/layer0.bias" in arrays


def test_collect_each_quality_and_determinism(use_bundle, tmp_path):
    mr = collect("mpe/spread", "medium-replay", None, tmp_path / "mr", seed=0, progress=False)
    total = use_bundle.meta["medium_replay"]["transitions"]
    segs = len(use_bundle.meta["medium_replay"]["schedule"])
    assert total <= mr.transitions < total + 25 * segs
    assert mr.generator["behaviour"]["schedule"] == use_bundle.meta["medium_replay"]["schedule"]
    small = collect("mpe/spread", "medium-replay", 500, tmp_path / "mr500", seed=0, progress=False)
    assert 500 <= small.transitions < 500 + 25 * segs
    a = collect("mpe/spread", "expert", 500, tmp_path / "e0", seed=0, progress=False)
    b = collect("mpe/spread", "expert", 500, tmp_path / "e0b", seed=0, progress=False)
    c = collect("mpe/spread", "expert", 500, tmp_path / "e1", seed=1, progress=False)
    assert [s["sha256"] for s in a.shards] == [s["sha256"] for s in b.shards]
    assert [s["sha256"] for s in a.shards] != [s["sha256"] for s in c.shards]
    for p in ("mr", "e0"):
        validate_dataset(tmp_path / p)
    arr = load_arrays(tmp_path / "e0", columns=["actions"])
    assert arr["actions"].min() >= 0.0 and arr["actions"].max() <= 1.0
    assert (
        a.generator["behaviour"]["npz_sha256"]
        == json.loads(json.dumps(a.generator))["behaviour"]["npz_sha256"]
    )
    # the expert data's mean return is the bundle's expert reference, within noise
    assert (
        abs(a.returns["mean"] - use_bundle.meta["expert"]["return"])
        < 3 * a.returns["std"] / np.sqrt(a.episodes) + 2.0
    )


def test_train_behaviour_cli_rejects_unknown_task(tmp_path, capsys):
    from plcql_ray.data.__main__ import main

    assert main(["train-behaviour", "--task", "mpe/nope", "--out", str(tmp_path)]) == 2
    assert "mpe/nope" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
