"""Sampled estimators of the penalty and the actor step (``penalty_agents`` and
``actor_agents`` = m): unbiased for the exact terms, their gradients routed as before."""

from __future__ import annotations

import math

import pytest
import torch

from plcql_ray.core import losses as L
from plcql_ray.core.batch import random_batch
from plcql_ray.core.config import ConfigError, CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater, _encode

N = 5
SPEC = AgentSpec.continuous(N, 12, 4, 2, low=0.0, high=1.0)
DSPEC = AgentSpec.discrete_agents(N, 12, 4, 5)
SMALL = dict(critic_hidden=(16, 16), actor_hidden=(16,), par_hidden=(16,), ensemble_size=3)


def _stats(spec):
    """Non-trivial input statistics, so the action normalisation is exercised."""
    g = torch.Generator().manual_seed(3)
    return {"state_mean": torch.randn(spec.state_dim, generator=g),
            "state_std": torch.rand(spec.state_dim, generator=g) + 0.5,
            "obs_mean": torch.randn(spec.n_agents, spec.obs_dim, generator=g),
            "obs_std": torch.rand(spec.n_agents, spec.obs_dim, generator=g) + 0.5,
            **({} if spec.discrete else {
                "actions_mean": torch.rand(spec.n_agents, spec.act_dim, generator=g),
                "actions_std": torch.rand(spec.n_agents, spec.act_dim, generator=g) + 0.2})}


def _updater(spec, **kw):
    up = PLCQLUpdater(CoreConfig(**{**SMALL, "variant": "k-n", "cf_weights":
                                    tuple(0.1 * (i + 1) for i in range(N)), **kw}), spec, seed=0)
    up.nets.set_input_stats(_stats(spec))
    return up


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_rows_equal_the_full_counterfactual_at_the_chosen_agents(spec):
    up = _updater(spec)
    b = random_batch(spec, 6)
    a = _encode(b.actions, spec)
    sel = L.sample_agents(N, 2, 6, torch.Generator().manual_seed(1))
    cols = torch.arange(6)[None]
    critic = up.nets.critic
    with torch.no_grad():
        if spec.discrete:
            full = critic.counterfactual_onehot(b.state, a)  # (E, n, B, K)
            rows = critic.counterfactual_rows(b.state, a, None, sel)
        else:
            cand, _ = up._cf_candidates(b, torch.Generator().manual_seed(2))
            full = critic.counterfactual(b.state, a, cand)
            rows = critic.counterfactual_rows(b.state, a, cand[sel, cols], sel)
    torch.testing.assert_close(rows, full[:, sel, cols], rtol=1e-5, atol=1e-5)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_sampled_penalty_averages_to_the_exact_term_over_agents(spec):
    # m = 1: each agent's row weighted n lambda_i; the average over the n choices is the
    # exact sum_i lambda_i LSE_i, row by row (the same candidates)
    exact_up = _updater(spec)
    b = random_batch(spec, 16)
    a = _encode(b.actions, spec)
    with torch.no_grad():
        c0, l0 = (None, 0.0) if spec.discrete else exact_up._cf_candidates(b, _gen(9))
        lg = b.legal.transpose(0, 1) if spec.discrete else None
        exact = float(exact_up._penalty_term(b.state, a, c0, l0, lg))
        cols = torch.arange(16)[None]
        vals = []
        for i in range(N):
            sel = torch.full((1, 16), i, dtype=torch.long)
            vals.append(float(exact_up._penalty_term(
                b.state, a, None if c0 is None else c0[sel, cols],
                l0 if isinstance(l0, float) else l0[sel, cols],
                None if lg is None else lg[sel, cols], sel, exact_up.cf_weights[sel] * N)))
    assert sum(vals) / N == pytest.approx(exact, rel=1e-5)


@pytest.mark.parametrize("m", [1, 2])
def test_sampled_penalty_is_unbiased_over_random_draws(m):
    """Many draws of the update's own sampler (agents and candidates): the mean matches
    the exact term's mean over the same number of candidate draws, within 4 standard
    errors of the measured spread."""
    up_s = _updater(SPEC, penalty_agents=m)
    up_e = _updater(SPEC)
    b = random_batch(SPEC, 32)
    a = _encode(b.actions, SPEC)
    draws = 400
    s_vals, e_vals = [], []
    with torch.no_grad():
        for d in range(draws):
            cand, logd, legal, sel, w = up_s._penalty_inputs(b, _gen(d))
            s_vals.append(float(up_s._penalty_term(b.state, a, cand, logd, legal, sel, w)))
            cand, logd, legal, _, _ = up_e._penalty_inputs(b, _gen(d))
            e_vals.append(float(up_e._penalty_term(b.state, a, cand, logd, legal)))
    s, e = torch.tensor(s_vals), torch.tensor(e_vals)
    se = math.sqrt(float(s.var()) / draws + float(e.var()) / draws)
    assert float(s.var()) > 0  # it is a random estimator
    assert abs(float(s.mean()) - float(e.mean())) < 4 * se


def test_sampled_actor_loss_is_unbiased_and_routes_gradients_to_chosen_agents():
    up = _updater(SPEC, actor_agents=1)
    b = random_batch(SPEC, 4)
    a = _encode(b.actions, SPEC)
    # the exact loss equals the average of the per-agent losses over every choice of agent
    exact = float(_updater(SPEC)._actor_loss(b, a).detach())
    # (the regulariser is over all agents in both; only the Q term is sampled)
    losses = []
    for i in range(N):
        sel_i = torch.full((1, 4), i, dtype=torch.long)
        act, pre = up.nets.actor(b.obs)
        cand = act[torch.arange(4)[None], sel_i].unsqueeze(2)
        q1 = up.nets.critic.counterfactual_rows(b.state, a, cand, sel_i, slice(0, 1), True)
        losses.append(float(L.actor_loss_continuous(q1[0, :, :, 0], pre, up.act_mask,
                                                    up.cfg.actor_reg, up.cfg.actor_reg_on
                                                    ).detach()))
    assert sum(losses) / N == pytest.approx(exact, rel=1e-5, abs=1e-6)
    # gradients (regulariser off, it reaches every actor): exactly the drawn agents'
    # actors move, and the critic gets nothing
    up = _updater(SPEC, actor_agents=1, actor_reg=0.0)
    chosen = set(L.sample_agents(N, 1, 4, _gen(7)).flatten().tolist())
    up.gen.manual_seed(7)  # the update's sampler makes the same draw
    up.nets.zero_grad(set_to_none=True)
    up._actor_loss(b, a).backward()
    assert all(p.grad is None or float(p.grad.abs().sum()) == 0
               for p in up.nets.critic.parameters())
    w_first = up.nets.actor.net.layers[0].weight.grad  # one block per agent
    moved = {i for i in range(N) if float(w_first[i].abs().sum()) > 0}
    assert moved == chosen and len(chosen) < N


def test_exact_default_and_validation():
    cfg = CoreConfig()
    assert cfg.penalty_agents == "all" and cfg.actor_agents == "all"
    assert CoreConfig(penalty_agents=3).sampled_agents("penalty_agents", 3) is None  # m = n
    assert CoreConfig(penalty_agents=1).sampled_agents("penalty_agents", 12) == 1
    for bad, msg in ((0, ">= 1"), ("some", "expected 'all'"), (True, "expected 'all'")):
        with pytest.raises(ConfigError, match=msg):
            CoreConfig(penalty_agents=bad).validate(3)
    with pytest.raises(ConfigError, match="actor_agents: 4 sampled agents, but the task has 3"):
        CoreConfig(actor_agents=4).validate(3)


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_sampled_updates_run_finite_for_every_variant(spec):
    for variant in ("plcql", "spacql", "cfcql"):
        cfg = CoreConfig(**{**SMALL, "variant": variant,
                            "ensemble_size": None if variant == "cfcql" else 3},
                         penalty_agents=1, actor_agents=2, policy_delay=1)
        up = PLCQLUpdater(cfg, spec, seed=0)
        for _ in range(2):
            r = up.update(random_batch(spec, 32))
        assert math.isfinite(float(r.critic.penalty)) and math.isfinite(float(r.actor.loss))
