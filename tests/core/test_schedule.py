"""CFCQL's training schedule, gradient clipping after the all-reduce, input normalisation
and the training reward scale, each against an independent recomputation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from plcql_ray.core.batch import random_batch
from plcql_ray.core.config import ConfigError, CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.steps import clip_grad_norm_per_group
from plcql_ray.core.update import PLCQLUpdater
from plcql_ray.data.prelearn import moments, prelearn_batch
from tests.core.oracles import concatenated_counterfactual, concatenated_forward

SPEC = AgentSpec.continuous(3, 12, 4, 2, low=0.0, high=1.0)
SMALL = dict(
    critic_hidden=(16, 16), actor_hidden=(16,), par_hidden=(16,), ensemble_size=4, cql_samples=4
)


def _snap(module):
    return [p.detach().clone() for p in module.parameters()]


def _moved(before, module):
    return any(not torch.equal(a, b) for a, b in zip(before, module.parameters()))


@pytest.mark.parametrize("target_update", ["with-actor", "every-step"])
def test_which_parameters_move_on_which_update(target_update):
    up = PLCQLUpdater(
        CoreConfig(**SMALL, policy_delay=3, target_update=target_update), SPEC, seed=0
    )
    nets, b = up.nets, random_batch(SPEC, 32)
    seen = []
    for u in range(6):
        snaps = {
            name: _snap(getattr(nets, name))
            for name in ("critic", "critic_target", "actor", "actor_target")
        }
        r = up.update(b)
        moved = {name: _moved(snaps[name], getattr(nets, name)) for name in snaps}
        seen.append(moved)
        actor_round = (u + 1) % 3 == 0  # the last update of each round of 3
        assert r.actor_updated is actor_round
        assert moved["critic"]  # every update is a critic step
        assert moved["actor"] is actor_round and moved["actor_target"] is actor_round
        assert moved["critic_target"] is (actor_round or target_update == "every-step")
    assert sum(m["critic_target"] for m in seen) == (2 if target_update == "with-actor" else 6)


def test_polyak_once_per_round_with_tau():
    up = PLCQLUpdater(CoreConfig(**SMALL, policy_delay=2, tau=0.25), SPEC, seed=1)
    b = random_batch(SPEC, 32)
    up.update(b)  # critic only: target unchanged
    tgt0 = _snap(up.nets.critic_target)
    up.update(b)  # round ends: target <- 0.75 target + 0.25 online, once
    for t0, t1, on in zip(tgt0, up.nets.critic_target.parameters(), up.nets.critic.parameters()):
        torch.testing.assert_close(t1, 0.75 * t0 + 0.25 * on.detach())


def test_critic_clip_after_the_all_reduce_at_cfcql_budget():
    """The hook (the all-reduce) replaces the gradients; clipping acts on what it leaves."""
    up = PLCQLUpdater(CoreConfig(**SMALL, policy_delay=1, max_grad_norm=0.5), SPEC, seed=0)
    reduced = {}

    def all_reduce(params):  # pretend another learner's gradients were averaged in
        for p in params:
            p.grad = torch.full_like(p, 3.0)
        reduced[len(params)] = [p.grad.clone() for p in params]

    up.grad_hook = all_reduce
    r = up.update(random_batch(SPEC, 32))
    critic = list(up.nets.critic.parameters())
    pre = reduced[len(critic)]
    pre_norm = torch.sqrt(sum((g**2).sum() for g in pre))
    limit = 0.5 * math.sqrt(4 / 2)  # E = 4: CFCQL's 0.5 per pair of members
    post_norm = torch.sqrt(sum((p.grad**2).sum() for p in critic))
    assert float(post_norm) == pytest.approx(limit, rel=1e-5)
    assert float(r.critic.grad_norm) == pytest.approx(float(pre_norm), rel=1e-6)
    for p, g in zip(critic, pre):  # same direction, only scaled
        torch.testing.assert_close(p.grad, g * (limit / pre_norm), rtol=1e-5, atol=1e-7)


def test_each_agents_actor_is_clipped_on_its_own():
    torch.manual_seed(0)
    # 3 agents' parameters stacked on the leading dim; agent 2's gradient is small
    w = torch.nn.Parameter(torch.zeros(3, 4, 5))
    bias = torch.nn.Parameter(torch.zeros(3, 1, 5))
    w.grad = torch.randn(3, 4, 5) * torch.tensor([10.0, 1.0, 0.01])[:, None, None]
    bias.grad = torch.randn(3, 1, 5)
    ref = []
    for i in range(3):  # torch's own clip on each agent's own network
        gi = [w.grad[i].clone(), bias.grad[i].clone()]
        params = [torch.nn.Parameter(torch.zeros_like(g)) for g in gi]
        for p, g in zip(params, gi):
            p.grad = g
        torch.nn.utils.clip_grad_norm_(params, 0.5)
        ref.append([p.grad for p in params])
    clip_grad_norm_per_group([w, bias], 0.5)
    for i in range(3):
        torch.testing.assert_close(w.grad[i], ref[i][0])
        torch.testing.assert_close(bias.grad[i], ref[i][1])


def test_input_norm_statistics_equal_numpy_and_are_applied():
    rng = np.random.default_rng(0)
    batches = [
        {
            "state": rng.normal(3.0, 2.0, (n, 12)).astype(np.float32),
            "obs": rng.normal(-1.0, 0.5, (n, 3, 4)).astype(np.float32),
        }
        for n in (100, 37, 250)
    ]
    st = moments(batches)
    state = np.concatenate([b["state"] for b in batches])
    obs = np.concatenate([b["obs"] for b in batches])
    np.testing.assert_allclose(st["state_mean"], state.mean(0), rtol=1e-5)
    np.testing.assert_allclose(st["state_std"], state.std(0), rtol=1e-4)
    np.testing.assert_allclose(st["obs_mean"], obs.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st["obs_std"], obs.std(0), rtol=1e-4)
    up = PLCQLUpdater(CoreConfig(**SMALL), SPEC, seed=0)
    up.nets.set_input_stats(st)
    s = torch.as_tensor(state[:5])
    torch.testing.assert_close(
        up.nets.critic.state_norm(s),
        torch.as_tensor((state[:5] - st["state_mean"]) / st["state_std"]),
    )
    # the actors' state dict (what evaluation workers load) carries the statistics
    actor_state = up.nets.actor.state_dict()
    np.testing.assert_allclose(actor_state["net.obs_norm.mean"].numpy(), st["obs_mean"])
    # and targets normalise alike
    torch.testing.assert_close(
        up.nets.critic_target.state_norm.inv_std, up.nets.critic.state_norm.inv_std
    )


def test_action_normalisation_is_folded_into_the_first_layer_exactly():
    """The fast counterfactual path (scale folded into w_a, shift in the base) equals the
    plain one that normalises every materialised joint input."""
    up = PLCQLUpdater(CoreConfig(**SMALL), SPEC, seed=0)
    g = torch.Generator().manual_seed(0)
    st = {
        "state_mean": torch.randn(12, generator=g),
        "state_std": torch.rand(12, generator=g) + 0.5,
        "obs_mean": torch.zeros(3, 4),
        "obs_std": torch.ones(3, 4),
        "actions_mean": torch.rand(3, 2, generator=g),
        "actions_std": torch.rand(3, 2, generator=g) * 0.3 + 0.05,
    }
    up.nets.set_input_stats(st)
    b = random_batch(SPEC, 16)
    cand = torch.rand(3, 16, 5, 2, generator=g)
    critic = up.nets.critic
    fast = critic.counterfactual(b.state, b.actions, cand)
    plain = concatenated_counterfactual(critic, b.state, b.actions, cand)
    torch.testing.assert_close(fast, plain, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(
        critic(b.state, b.actions),
        concatenated_forward(critic, b.state, b.actions),
        rtol=1e-4,
        atol=1e-5,
    )
    # and the normalisation really acts: the same critic without stats differs
    raw = PLCQLUpdater(CoreConfig(**SMALL), SPEC, seed=0).nets.critic
    assert not torch.allclose(raw(b.state, b.actions), critic(b.state, b.actions))


def test_constant_inputs_are_centred_not_blown_up():
    up = PLCQLUpdater(CoreConfig(**SMALL), SPEC, seed=0)
    st = {
        "state_mean": np.full(12, 2.0),
        "state_std": np.r_[np.zeros(2), np.ones(10)],
        "obs_mean": np.zeros((3, 4)),
        "obs_std": np.ones((3, 4)),
    }
    up.nets.set_input_stats(st)
    out = up.nets.critic.state_norm(torch.full((1, 12), 5.0))
    torch.testing.assert_close(out, torch.full((1, 12), 3.0))


def test_actor_output_layer_starts_small():
    up = PLCQLUpdater(CoreConfig(**SMALL), SPEC, seed=0)
    w = up.nets.actor.net.layers[-1].weight
    assert float(w.detach().abs().max()) <= 3e-3


def test_reward_scale_enters_the_td_target():
    cfg = CoreConfig(**SMALL, variant="k-n", reward_scale=0.25)
    a, b_ = (
        PLCQLUpdater(cfg, SPEC, seed=4),
        PLCQLUpdater(cfg.replace(reward_scale=None), SPEC, seed=4),
    )
    b = random_batch(SPEC, 32)
    ya, yb = a.par_target(b).y, b_.par_target(b).y
    torch.testing.assert_close(ya - yb, (0.25 - 1.0) * b.reward)


def test_state_from_observations():
    rng = np.random.default_rng(0)
    batch = {
        "state": rng.normal(size=(4, 62)),
        "obs": rng.normal(size=(4, 3, 16)),
        "next_state": rng.normal(size=(4, 62)),
        "next_obs": rng.normal(size=(4, 3, 16)),
        "actions": rng.random((4, 3, 5)),
        "next_actions": rng.random((4, 3, 5)),
        "reward": rng.normal(size=4),
        "has_next_actions": np.ones(4, bool),
        "terminated": np.zeros(4, bool),
    }
    out = prelearn_batch(batch, False, "obs")
    assert out["state"].shape == (4, 48)
    np.testing.assert_array_equal(out["state"][:, 16:32], batch["obs"][:, 1].astype(np.float32))
    np.testing.assert_array_equal(
        out["next_state"][:, 32:], batch["next_obs"][:, 2].astype(np.float32)
    )
    env = prelearn_batch(batch, False, "env")
    np.testing.assert_array_equal(env["state"], batch["state"].astype(np.float32))


def test_new_fields_validate():
    with pytest.raises(ConfigError, match="penalty_form: 'expectation' is defined for continuous"):
        CoreConfig(penalty_form="expectation").validate(3, discrete=True)
    CoreConfig(penalty_form="expectation").validate(3, discrete=False)
    for kw, msg in (
        (dict(target_update="sometimes"), "target_update"),
        (dict(input_norm="batchnorm"), "input_norm"),
        (dict(bandit_reward="other"), "bandit_reward"),
        (dict(state_source="both"), "state_source"),
        (dict(max_grad_norm=0.0), "max_grad_norm"),
        (dict(reward_scale=-1.0), "reward_scale"),
    ):
        with pytest.raises(ConfigError, match=msg):
            CoreConfig(**kw).validate(3)
