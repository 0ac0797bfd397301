"""PLCQL through RLlib on 2 CPUs with a small real dataset."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

from plcql_ray.algorithm import PLCQLConfig
from plcql_ray.core.config import ConfigError
from plcql_ray.runstate import UnsafeCheckpointError

pytestmark = [pytest.mark.ray, pytest.mark.timeout(600)]

SMALL = dict(
    critic_hidden=(32, 32),
    actor_hidden=(32,),
    par_hidden=(16,),
    ensemble_size=4,
    updates_per_iteration=5,
    train_batch_size_per_learner=64,
)


def _config(path, num_learners=0, **kw):
    return (
        PLCQLConfig()
        .dataset(str(path))
        .training(**{**SMALL, **kw})
        .learners(num_learners=num_learners)
        .debugging(seed=3)
        .evaluation_plcql(episodes=2, workers=2, num_cpus=0.25)
    )


def _learner_metrics(result):
    return result["learners"]["default_policy"]


@pytest.mark.parametrize("num_learners", [0, 1])
def test_single_learner_trains_with_finite_losses(spread_dataset, ray_local, num_learners):
    algo = _config(spread_dataset, num_learners).build_algo()
    try:
        for _ in range(2):
            m = _learner_metrics(algo.train())
        for key in (
            "losses/critic_td",
            "losses/penalty",
            "losses/actor",
            "par/policy_loss",
            "par/value_loss",
            "q/mean",
        ):
            assert math.isfinite(m[key]), key
        assert m["num_updates"] == 10
        assert 1.0 <= m["par/mean_k"] <= 3.0
        ev = algo.evaluate_actors(episodes=2)
        assert ev.episodes == 2 and math.isfinite(ev.return_mean)
    finally:
        algo.stop()


def test_two_learners_data_parallel(spread_dataset, ray_local):
    algo = _config(spread_dataset, num_learners=2).build_algo()
    try:
        assert sum(algo.rows_per_learner) == 2000
        assert all(r == 1000 for r in algo.rows_per_learner)  # each its own split
        m = _learner_metrics(algo.train())
        assert math.isfinite(m["losses/critic_td"]) and math.isfinite(m["par/policy_loss"])
        # gradients are averaged: both learners hold identical networks afterwards
        states = [
            r.get()
            for r in algo.learner_group.foreach_learner(
                lambda learner: {
                    k: v.detach().cpu().clone()
                    for k, v in learner.module["default_policy"].nets.state_dict().items()
                }
            )
        ]
        assert len(states) == 2
        for k in states[0]:
            torch.testing.assert_close(states[0][k], states[1][k], msg=k)
        # ... but they trained on different data: the update counter and RNGs differ per rank
        ranks = [r.get() for r in algo.learner_group.foreach_learner(lambda l: l._rank)]
        assert sorted(ranks) == [0, 1]
        # input normalisation: statistics of the WHOLE dataset (not a learner's split),
        # identical on both learners, equal to NumPy's; spread's state is its obs concatenated
        from plcql_ray.data.reader import load_arrays

        a = load_arrays(spread_dataset)
        obs = a["obs"].astype(np.float64)
        state = obs.reshape(len(obs), -1)
        got = [r.get() for r in algo.learner_group.foreach_learner(lambda l: l.input_stats())]

        def inv(std):  # constant inputs (std <= 1e-2) are centred, not scaled
            return np.where(std > 1e-2, 1 / np.maximum(std, 1e-2), 1.0)

        for st in got:
            np.testing.assert_allclose(st["obs_mean"], obs.mean(0), rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(st["obs_inv_std"], inv(obs.std(0)), rtol=1e-3)
            np.testing.assert_allclose(st["state_mean"], state.mean(0), rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(st["state_inv_std"], inv(state.std(0)), rtol=1e-3)
            acts = a["actions"].astype(np.float64)
            np.testing.assert_allclose(st["actions_mean"], acts.mean(0), rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(st["actions_inv_std"], inv(acts.std(0)), rtol=1e-3)
        for k in got[0]:
            np.testing.assert_array_equal(got[0][k], got[1][k])
        cfg = algo.config.core_config()
        assert cfg.reward_scale == 1.0 and cfg.state_source == "obs"  # spread: as stored
    finally:
        algo.stop()


def test_checkpoint_restore_continues_identically(spread_dataset, ray_local, tmp_path):
    algo = _config(spread_dataset).build_algo()
    try:
        algo.train()
        algo.train()
        algo.save_to_path(str(tmp_path / "ck"))
        expected = _learner_metrics(algo.train())
    finally:
        algo.stop()
    # a copy whose learner state asks for a function when unpickled (any code could run)
    import pickle
    import shutil

    bad = tmp_path / "tampered"
    shutil.copytree(tmp_path / "ck", bad)
    (bad / "learner_group" / "learner" / "state.pkl").write_bytes(
        pickle.dumps({"x": os.system})
    )  # (not print: Ray may have replaced it)
    other = _config(spread_dataset).debugging(seed=123).build_algo()
    try:
        other.restore_from_path(str(tmp_path / "ck"))
        got = _learner_metrics(other.train())
        with pytest.raises(
            UnsafeCheckpointError,
            match=r"tampered/learner_group/learner: a checkpoint state file "
            r"needs (posix|os).system, which is not plain data",
        ):
            other.restore_from_path(str(bad))
    finally:
        other.stop()
    assert got["num_updates"] == expected["num_updates"] == 15
    for k in (
        "losses/critic_td",
        "losses/penalty",
        "losses/actor",
        "par/policy_loss",
        "par/mean_k",
        "q/mean",
        "par/r_par",
    ):
        assert got[k] == pytest.approx(expected[k], rel=1e-6, abs=1e-7), k


def test_config_errors_before_ray(tmp_path, spread_dataset):
    with pytest.raises(ConfigError, match="no such dataset directory"):
        PLCQLConfig().dataset(str(tmp_path / "missing")).check()
    with pytest.raises(ConfigError, match="does not match the dataset"):
        PLCQLConfig().dataset(str(spread_dataset), task="mpe/tag").check()
    with pytest.raises(ConfigError, match="temperature: must be > 0"):
        PLCQLConfig().dataset(str(spread_dataset)).training(temperature=0.0).check()
    with pytest.raises(ConfigError, match=r"k: must be within 1..n \(n = 3\)"):
        PLCQLConfig().dataset(str(spread_dataset)).training(variant="fixed-k", k=5).check()


def test_rl_module_inference_uses_only_local_observations(spread_dataset, ray_local):
    cfg = _config(spread_dataset)
    cfg.validate()
    module = cfg.get_default_rl_module_spec().build()
    obs = torch.randn(4, 3, 18)
    a = module.forward_inference({"obs": obs})["actions"]
    assert a.shape == (4, 3, 5) and (a >= 0).all() and (a <= 1).all()
    # agent 0's action does not depend on agent 1's observation (decentralised)
    obs2 = obs.clone()
    obs2[:, 1] += 1.0
    a2 = module.forward_inference({"obs": obs2})["actions"]
    np.testing.assert_allclose(a[:, 0].numpy(), a2[:, 0].numpy())


def test_training_builder_covers_every_core_field():
    """Every CoreConfig field is a keyword of PLCQLConfig.training() (documented in its
    docstring) and round-trips."""
    from dataclasses import fields

    from plcql_ray.core.config import CoreConfig

    names = [f.name for f in fields(CoreConfig)]
    assert [n for n in names if f"    {n} (" not in PLCQLConfig.training.__doc__] == []
    values = {
        "variant": "fixed-k",
        "k": 2,
        "temperature": 3.5,
        "alpha": 0.25,
        "compile": True,
        "penalty_precision": "bfloat16",
        "gamma": 0.9,
    }
    cfg = PLCQLConfig().training(**values)
    core = cfg.core_config()
    assert all(getattr(core, k) == v for k, v in values.items())
    assert cfg.gamma == 0.9  # RLlib's own gamma follows


def _train_one_iteration_with_finite_losses(algo) -> None:
    m = _learner_metrics(algo.train())
    for key in ("losses/critic_td", "losses/penalty", "par/policy_loss", "q/mean"):
        assert math.isfinite(m[key]), key


def test_discrete_task_trains_and_evaluates(tmp_path, ray_local):
    from plcql_ray.data.collect import collect

    path = tmp_path / "spread-discrete"
    collect("mpe/spread-discrete", "random", 500, path, seed=0, progress=False)
    algo = _config(path).build_algo()
    try:
        _train_one_iteration_with_finite_losses(algo)
        ev = algo.evaluate_actors(episodes=2)
        assert ev.episodes == 2 and math.isfinite(ev.return_mean)
    finally:
        algo.stop()


def test_maicq_trains_its_own_critic_evaluates_and_restores(tmp_path, ray_local):
    """A method with networks of its own (maicq's factorised critic) through RLlib: the
    learner registers their optimiser, a checkpoint carries both, and a restored copy
    continues with the same numbers."""
    from plcql_ray.data.collect import collect

    path = tmp_path / "spread-discrete"
    collect("mpe/spread-discrete", "random", 500, path, seed=0, progress=False)
    kw = dict(variant="maicq", maicq_hidden=(32, 32))
    algo = _config(path, **kw).build_algo()
    try:
        first = _learner_metrics(algo.train())
        assert math.isfinite(first["losses/critic_td"]) and first["grad/critic_norm"] > 0
        algo.save_to_path(str(tmp_path / "ck"))
        expected = _learner_metrics(algo.train())
        ev = algo.evaluate_actors(episodes=2)
        assert ev.episodes == 2 and math.isfinite(ev.return_mean)
    finally:
        algo.stop()
    other = _config(path, **kw).debugging(seed=123).build_algo()
    try:
        other.restore_from_path(str(tmp_path / "ck"))
        got = _learner_metrics(other.train())
    finally:
        other.stop()
    assert got["num_updates"] == expected["num_updates"] == 10
    for k in ("losses/critic_td", "losses/actor", "q/mean", "grad/critic_norm"):
        assert got[k] == pytest.approx(expected[k], rel=1e-6, abs=1e-7), k


def test_smax_map_trains_and_reports_a_win_rate(tmp_path, ray_local):
    """SMAX through the algorithm: the medium data of the shipped 2s3z policies, one
    training iteration with finite losses, and an evaluation that reports the win rate
    and its interval (vectorised battles)."""
    pytest.importorskip("jaxmarl")
    from plcql_ray.data.collect import collect

    path = tmp_path / "2s3z"
    card = collect("smax/2s3z", "medium", 300, path, seed=0, progress=False)
    assert 0.0 <= card.returns["win_rate"] <= 1.0
    algo = _config(path).build_algo()
    try:
        _train_one_iteration_with_finite_losses(algo)
        ev = algo.evaluate_actors(episodes=8)
        assert ev.episodes == 8 and 0.0 <= ev.win_rate <= 1.0
        lo, hi = ev.win_ci
        assert lo <= ev.win_rate <= hi
    finally:
        algo.stop()


def test_batch_input_norm_trains_evaluates_and_restores(spread_dataset, ray_local, tmp_path):
    # CFCQL's input BatchNorm (input_norm: batch) through the whole stack: a remote
    # learner, evaluation workers rebuilding the actors with BatchNorm's parameters, and
    # a checkpoint that restores them
    algo = _config(spread_dataset, num_learners=1, input_norm="batch").build_algo()
    try:
        for _ in range(2):
            m = _learner_metrics(algo.train())
        assert math.isfinite(m["losses/critic_td"]) and math.isfinite(m["losses/actor"])
        state = [
            r.get()
            for r in algo.learner_group.foreach_learner(
                lambda learner: {
                    k: v.detach().cpu().clone()
                    for k, v in learner.module["default_policy"].nets.state_dict().items()
                }
            )
        ][0]
        # the learned scale moved off 1 (it is trained with the critic), and the dataset's
        # statistics are set for eval mode
        assert not torch.allclose(state["critic.bn_s_weight"], torch.ones(1))
        assert not torch.allclose(state["actor.net.obs_norm.weight"], torch.ones(1))
        assert not torch.allclose(state["critic.state_norm.mean"], torch.zeros(1))
        ev = algo.evaluate_actors(episodes=2)
        assert ev.episodes == 2 and math.isfinite(ev.return_mean)
        algo.save_to_path(str(tmp_path / "ck"))
        expected = _learner_metrics(algo.train())
    finally:
        algo.stop()
    other = (
        _config(spread_dataset, num_learners=1, input_norm="batch").debugging(seed=123).build_algo()
    )
    try:
        other.restore_from_path(str(tmp_path / "ck"))
        got = _learner_metrics(other.train())
    finally:
        other.stop()
    for k in ("losses/critic_td", "losses/penalty", "losses/actor", "q/mean"):
        assert got[k] == pytest.approx(expected[k], rel=1e-5, abs=1e-6), k
