"""Task registry: the real mpe2 environments and their specs."""

from __future__ import annotations

import numpy as np
import pytest

from plcql_ray.envs import get_task, list_tasks


def test_spread_spec_matches_mpe2():
    spec = get_task("mpe/spread").spec
    assert spec.n_agents == 3 and spec.obs_sizes == (18, 18, 18) and spec.state_size == 54
    assert spec.action_kind == "continuous" and spec.action_sizes == (5, 5, 5)
    assert spec.action_low[0] == (0.0,) * 5 and spec.action_high[0] == (1.0,) * 5
    assert spec.episode_length == 25
    assert spec.reference_returns["random"] == pytest.approx(-74.868)


def test_spread_with_n_agents_and_discrete():
    assert get_task("mpe/spread-n6").spec.n_agents == 6
    d = get_task("mpe/spread-discrete").spec
    assert d.action_kind == "discrete" and d.num_actions == (5, 5, 5)
    assert d.reference_returns["random"] == pytest.approx(-78.878)
    task = get_task("mpe/spread-discrete")
    env = task.make_env()
    obs, _ = env.reset(seed=0)
    assert task.legal_actions(env, obs).shape == (3, 5) and task.legal_actions(env, obs).all()
    state = task.state(env, obs)
    assert state.shape == (54,) and np.allclose(state[:18], obs["agent_0"])


def test_unknown_task_lists_known_ones():
    with pytest.raises(KeyError, match="unknown task 'mpe/nope'; known tasks: mpe/spread"):
        get_task("mpe/nope")
    assert "mpe/spread-discrete" in list_tasks()
