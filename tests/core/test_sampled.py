"""Sampled estimators of the penalty and the actor step (``penalty_agents`` and
``actor_agents`` = m): unbiased for the exact terms, their gradients routed as before."""

from __future__ import annotations

import math

import pytest
import torch

from plcql_ray.core import losses
from plcql_ray.core.batch import encode_actions as _encode
from plcql_ray.core.batch import random_batch
from plcql_ray.core.config import ConfigError, CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

N = 5
SPEC = AgentSpec.continuous(N, 12, 4, 2, low=0.0, high=1.0)
DSPEC = AgentSpec.discrete_agents(N, 12, 4, 5)
SMALL = dict(critic_hidden=(16, 16), actor_hidden=(16,), par_hidden=(16,), ensemble_size=3)


def _stats(spec):
    """Non-trivial input statistics, so the action normalisation is exercised."""
    g = torch.Generator().manual_seed(3)
    return {
        "state_mean": torch.randn(spec.state_dim, generator=g),
        "state_std": torch.rand(spec.state_dim, generator=g) + 0.5,
        "obs_mean": torch.randn(spec.n_agents, spec.obs_dim, generator=g),
        "obs_std": torch.rand(spec.n_agents, spec.obs_dim, generator=g) + 0.5,
        **(
            {}
            if spec.discrete
            else {
                "actions_mean": torch.rand(spec.n_agents, spec.act_dim, generator=g),
                "actions_std": torch.rand(spec.n_agents, spec.act_dim, generator=g) + 0.2,
            }
        ),
    }


def _updater(spec, **kw):
    up = PLCQLUpdater(
        CoreConfig(
            **{
                **SMALL,
                "variant": "k-n",
                "cf_weights": tuple(0.1 * (i + 1) for i in range(N)),
                **kw,
            }
        ),
        spec,
        seed=0,
    )
    up.nets.set_input_stats(_stats(spec))
    return up


@pytest.mark.parametrize("n,m,B", [(5, 1, 32), (5, 2, 32), (3, 1, 1024), (4, 3, 6), (5, 5, 7)])
def test_agent_rows_draw_m_distinct_agents_per_transition_in_equal_shares(n, m, B):
    rows = losses.agent_rows(n, m, B, torch.Generator().manual_seed(0))
    valid = rows.weight > 0
    assert rows.idx.shape == (n, m * -(-B // n))
    drawn = torch.zeros(n, B, dtype=torch.long)  # how often (agent, transition) appears
    for i in range(n):
        drawn[i].index_add_(
            0, rows.idx[i][valid[i]], torch.ones(int(valid[i].sum()), dtype=torch.long)
        )
    assert drawn.max() <= 1  # no agent twice in a transition
    assert (drawn.sum(0) == m).all()  # exactly m agents per transition
    share = valid.sum(1)  # each agent's rows: m B / n, give or take m
    assert int(share.max() - share.min()) <= m and int(share.sum()) == m * B
    assert torch.all(rows.weight[valid] == n / m) and torch.all(rows.weight[~valid] == 0)
    padded = losses.agent_rows(
        n, m, B, torch.Generator().manual_seed(0), slots=rows.idx.shape[1] + 3
    )
    assert torch.equal(padded.idx[:, :-3], rows.idx) and float(padded.weight[:, -3:].sum()) == 0
    with pytest.raises(ValueError, match="slots"):
        losses.agent_rows(n, m, B, slots=rows.idx.shape[1] - 1)


@pytest.mark.parametrize("n,m,B", [(5, 1, 32), (5, 2, 12), (3, 2, 4)])
def test_agent_rows_draw_each_agent_with_probability_m_over_n(n, m, B):
    # B not a multiple of n: the agents' labels are permuted, so no agent is favoured
    draws, g = 4000, torch.Generator().manual_seed(1)
    freq = torch.zeros(n, B)
    for _ in range(draws):
        rows = losses.agent_rows(n, m, B, g)
        v = rows.weight > 0
        for i in range(n):
            freq[i, rows.idx[i][v[i]]] += 1
    p, se = freq / draws, math.sqrt(m / n * (1 - m / n) / draws)
    assert float((p - m / n).abs().max()) < 4.5 * se  # max of n B cells


def _rows_of(x, rows):
    """Agent-major (n, B, ...) tensor at the rows' transitions: (n, R, ...)."""
    return x[torch.arange(x.shape[0])[:, None], rows.idx]


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_rows_equal_the_full_counterfactual_at_the_chosen_agents(spec):
    up = _updater(spec)
    b = random_batch(spec, 6)
    a = _encode(b.actions, spec)
    rows = losses.agent_rows(N, 2, 6, torch.Generator().manual_seed(1))
    critic = up.nets.critic
    with torch.no_grad():
        if spec.discrete:
            full = critic.counterfactual_onehot(b.state, a)  # (E, n, B, K)
            q = critic.counterfactual_rows(b.state[rows.idx], a[rows.idx], None)
        else:
            cand, _ = up.path.penalty.candidates(b, torch.Generator().manual_seed(2))
            full = critic.counterfactual(b.state, a, cand)
            q = critic.counterfactual_rows(b.state[rows.idx], a[rows.idx], _rows_of(cand, rows))
    E = full.shape[0]
    ref = torch.stack([_rows_of(full[e], rows) for e in range(E)])
    torch.testing.assert_close(q, ref, rtol=1e-5, atol=1e-5)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("sampling", ["uniform", "uniform+policy"])
def test_candidates_drawn_for_the_chosen_rows_only(sampling):
    """The sampled penalty draws candidates only at its rows: with every transition as
    every agent's rows, the same generator gives exactly the exact term's candidates;
    for real rows the policy part is centred on the rows' own actions."""
    up = _updater(SPEC, cql_sampling=sampling)
    b = random_batch(SPEC, 12)
    every = torch.arange(12).repeat(N, 1)
    with torch.no_grad():
        full, lf = up.path.penalty.candidates(b, _gen(4))
        rows, lr = up.path.penalty.candidates(b, _gen(4), every)
        assert torch.equal(full, rows) and torch.equal(torch.as_tensor(lf), torch.as_tensor(lr))
        idx = losses.agent_rows(N, 1, 12, _gen(5)).idx  # (N, R), R = 3
        cand, logd = up.path.penalty.candidates(b, _gen(6), idx)
        M = up.cfg.cql_samples
        assert cand.shape == (N, idx.shape[1], M * (3 if sampling != "uniform" else 1), 2)
        assert logd.shape == cand.shape[:3]
        assert float(cand.min()) >= 0.0 and float(cand.max()) <= 1.0
        if sampling != "uniform":
            pi = up.nets.actor(b.obs)[0].transpose(0, 1)  # (N, B, A)
            own = pi[torch.arange(N)[:, None], idx]  # (N, R, A)
            dev = (cand[:, :, M : 2 * M] - own[:, :, None]).abs()
            assert float(dev.mean()) < 3 * up.cfg.cql_policy_noise  # near their own pi


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_sampled_penalty_with_every_row_at_weight_lambda_is_the_exact_term(spec):
    # every agent at every transition, weight lambda_i: the rows' term is the exact sum
    # sum_i lambda_i LSE_i, so the rows, their weighting and the reduction are the same
    up = _updater(spec)
    b = random_batch(spec, 16)
    a = _encode(b.actions, spec)
    every = losses.AgentRows(torch.arange(16).repeat(N, 1), torch.ones(N, 16))
    with torch.no_grad():
        c0, l0 = (None, 0.0) if spec.discrete else up.path.penalty.candidates(b, _gen(9))
        lg = b.legal.transpose(0, 1) if spec.discrete else None
        exact = float(up.path.penalty.term(b.state, a, c0, l0, lg))
        rows = float(
            up.path.penalty.term(
                b.state[every.idx],
                a[every.idx],
                None if c0 is None else _rows_of(c0, every),
                l0 if isinstance(l0, float) else _rows_of(l0, every),
                None if lg is None else _rows_of(lg, every),
                up.cf_weights[:, None] * every.weight,
            )
        )
    assert rows == pytest.approx(exact, rel=1e-5)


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
            p = up_s.path.penalty.inputs(b, a, _gen(d))
            assert p.row_weights is not None and p.s.shape[:2] == p.row_weights.shape
            s_vals.append(float(up_s.path.penalty.term(*p[:5], p.row_weights)))
            p = up_e.path.penalty.inputs(b, a, _gen(d))
            e_vals.append(float(up_e.path.penalty.term(*p[:5])))
    s, e = torch.tensor(s_vals), torch.tensor(e_vals)
    se = math.sqrt(float(s.var()) / draws + float(e.var()) / draws)
    assert float(s.var()) > 0  # it is a random estimator
    assert abs(float(s.mean()) - float(e.mean())) < 4 * se


def test_sampled_penalty_gradient_sums_its_chunks_exactly():
    # the sampled rows run in chunks of slots as the exact term's run in chunks of
    # transitions: the chunked backward equals one unchunked pass, bit for bit up to fp
    b = random_batch(SPEC, 64)
    a = _encode(b.actions, SPEC)
    grads = []
    for chunk in (7, 0):  # 0: the whole batch in one chunk
        up = _updater(SPEC, penalty_agents=2, penalty_chunk=chunk or 10_000)
        up.nets.critic.zero_grad(set_to_none=True)
        up.path.penalty.backward(b, a, "float32", False, _gen(3))
        grads.append(
            torch.cat([p.grad.flatten() for p in up.nets.critic.parameters() if p.grad is not None])
        )
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-5, atol=1e-6)


def test_sampled_actor_loss_is_unbiased_and_routes_gradients_to_chosen_agents():
    b = random_batch(SPEC, 8)
    a = _encode(b.actions, SPEC)
    exact = float(_updater(SPEC).actor_objective.loss(b, a)[0].detach())
    # many draws of the update's sampler average to the exact loss (the regulariser is
    # over all agents in both; only the Q term is sampled)
    up = _updater(SPEC, actor_agents=1)
    with torch.no_grad():
        vals = torch.tensor([float(up.actor_objective.loss(b, a)[0]) for _ in range(600)])
    se = float(vals.std()) / math.sqrt(len(vals))
    assert float(vals.std()) > 0 and abs(float(vals.mean()) - exact) < 4 * se
    # gradients (regulariser off, it reaches every actor): exactly the drawn agents'
    # actors move, and the critic gets nothing; B < n, so some agents are not drawn
    b = random_batch(SPEC, 3)
    a = _encode(b.actions, SPEC)
    up = _updater(SPEC, actor_agents=1, actor_reg=0.0)
    rows = losses.agent_rows(N, 1, 3, _gen(7))
    chosen = {i for i in range(N) if float(rows.weight[i].sum()) > 0}
    up.gen.manual_seed(7)  # the update's sampler makes the same draw
    up.nets.zero_grad(set_to_none=True)
    up.actor_objective.loss(b, a)[0].backward()
    assert all(
        p.grad is None or float(p.grad.abs().sum()) == 0 for p in up.nets.critic.parameters()
    )
    w_first = up.nets.actor.net.layers[0].weight.grad  # one block per agent
    moved = {i for i in range(N) if float(w_first[i].abs().sum()) > 0}
    assert moved == chosen and len(chosen) == 3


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
        cfg = CoreConfig(
            **{**SMALL, "variant": variant, "ensemble_size": None if variant == "cfcql" else 3},
            penalty_agents=1,
            actor_agents=2,
            policy_delay=1,
        )
        up = PLCQLUpdater(cfg, spec, seed=0)
        for _ in range(2):
            r = up.update(random_batch(spec, 32))
        assert math.isfinite(float(r.critic.penalty)) and math.isfinite(float(r.actor.loss))
