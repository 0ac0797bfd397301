"""`data build`: every quality from the shipped behaviour policies, resumable, deterministic."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from plcql_ray.data import cache, validate_dataset
from plcql_ray.data.collect import QUALITIES


@pytest.fixture
def tiny_scale(monkeypatch, tmp_path):
    monkeypatch.setenv("PLCQL_RAY_CACHE", str(tmp_path / "cache"))
    monkeypatch.setitem(
        cache.SCALES, "tiny", {"random": 300, "medium-replay": 400, "medium": 300, "expert": 300}
    )
    return tmp_path / "cache"


def _checksums(paths):
    return {
        q: [s["sha256"] for s in json.loads((p / "card.json").read_text())["shards"]]
        for q, p in paths.items()
    }


def test_build_all_qualities_resume_and_identical_checksums(tiny_scale):
    paths = cache.build("mpe/spread", "tiny", progress=False, log=lambda *a: None)
    assert list(paths) == list(QUALITIES)
    cards = {q: validate_dataset(p) for q, p in paths.items()}
    for q, c in cards.items():
        assert c.quality == q and c.task == "mpe/spread"
        assert c.reference_returns["expert"] is not None and c.transitions >= 300
    assert cards["medium-replay"].generator["behaviour"]["schedule"][0]["policy"] == "random"
    first = _checksums(paths)
    # interrupted build: one quality missing -> only that one is rebuilt
    import shutil

    shutil.rmtree(paths["medium"])
    mtime = (paths["expert"] / "card.json").stat().st_mtime_ns
    logs = []
    again = cache.build("mpe/spread", "tiny", progress=False, log=logs.append)
    assert (paths["expert"] / "card.json").stat().st_mtime_ns == mtime
    assert sum("complete, kept" in x for x in logs) == 3
    assert _checksums(again) == first  # same seed -> byte-identical shards
    other = cache.build(
        "mpe/spread", "tiny", seed=1, qualities=["expert"], progress=False, log=lambda *a: None
    )
    assert _checksums(other)["expert"] != first["expert"]


def test_list_shows_normalised_scores(tiny_scale):
    cache.build(
        "mpe/spread", "tiny", qualities=["random", "expert"], progress=False, log=lambda *a: None
    )
    out = subprocess.run(
        [sys.executable, "-m", "plcql_ray.data", "list"],
        capture_output=True,
        text=True,
        env={**__import__("os").environ, "PLCQL_RAY_CACHE": str(tiny_scale)},
    )
    assert out.returncode == 0, out.stderr
    rows = [ln.split() for ln in out.stdout.splitlines() if ln.startswith("mpe/spread")]
    scores = {r[1]: float(r[6]) for r in rows}
    assert scores["expert"] > 80 and abs(scores["random"]) < 25


def test_build_unknown_task_or_scale(tiny_scale):
    with pytest.raises(KeyError, match="unknown task"):
        cache.build("mpe/nope", "tiny")
    with pytest.raises(ValueError, match="unknown scale 'huge'"):
        cache.build("mpe/spread", "huge")
    assert not (tiny_scale / "datasets").exists()


@pytest.mark.slow
def test_build_small_spread_meets_the_quality_order(tmp_path):
    """`data build --task mpe/spread --scale small` (the acceptance run, a few minutes)."""
    env = {**__import__("os").environ, "PLCQL_RAY_CACHE": str(tmp_path)}
    out = subprocess.run(
        [sys.executable, "-m", "plcql_ray.data", "build", "--task", "mpe/spread", "--quiet"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert out.returncode == 0, out.stderr
    score = {}
    for ln in out.stdout.splitlines():
        if ln.startswith("mpe/spread/"):
            q = ln.split(":")[0].split("/")[-1]
            score[q] = float(ln.split("normalised ")[1].split()[0])
    assert score["expert"] > score["medium"] > score["random"]
    assert 30 <= score["medium"] <= 70
    assert score["random"] < score["medium-replay"] < score["medium"]


def test_collect_draws_actions_apart_from_the_env_reset(tmp_path):
    """The behaviour's RNG is its own stream: one generator seeded like the env's reset
    made the first random actions equal the agents' start positions (obs[..., 2:4])."""
    from plcql_ray.data.collect import collect
    from plcql_ray.data.reader import load_arrays

    collect("mpe/spread-omar", "random", 50, tmp_path / "r", seed=0, progress=False)
    a = load_arrays(tmp_path / "r", columns=["actions", "obs"])
    first, start = a["actions"][0], a["obs"][0][:, 2:4]
    assert first.shape == start.shape == (3, 2)
    assert np.abs(first - start).min() > 1e-3, (first, start)
    assert np.abs(a["actions"]).max() <= 1.0
