"""The full update: variants, gradient routing, oracle equality, config errors, resume."""

from __future__ import annotations

import math

import pytest
import torch

from plcql_ray.core.batch import random_batch
from plcql_ray.core.config import ConfigError, CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater
from tests.core.oracles import concatenated_forward

SPEC = AgentSpec.continuous(3, 12, 4, 2, low=0.0, high=1.0)
DSPEC = AgentSpec.discrete_agents(3, 12, 4, 5)
SMALL = dict(critic_hidden=(16, 16), actor_hidden=(16,), par_hidden=(16,), ensemble_size=4)


def _cfg(**kw):
    return CoreConfig(**{**SMALL, **kw})


@pytest.mark.parametrize("variant", ["plcql", "plcql-w1", "fixed-k", "k-n", "spacql", "cfcql"])
@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_every_variant_runs_finite(variant, spec):
    cfg = _cfg(
        variant=variant,
        k=2 if variant == "fixed-k" else None,
        ensemble_size=None if variant == "cfcql" else 4,
    )
    up = PLCQLUpdater(cfg, spec, seed=1)
    b = random_batch(spec, 64)
    for _ in range(3):
        r = up.update(b)
    m = r.metrics()
    for name in (
        "losses/critic_td",
        "losses/penalty",
        "q/mean",
        "q/target_mean",
        "par/r_par",
        "grad/critic_norm",
    ):
        assert math.isfinite(m[name]), name
    assert math.isnan(m["par/u_q"]) if variant == "spacql" else math.isfinite(m["par/u_q"])
    assert r.target_evals_per_transition == (3 if variant == "spacql" else 1)
    if variant == "cfcql":
        assert up.nets.critic.ensemble == 2
    if variant in ("plcql", "plcql-w1"):
        assert math.isfinite(r.par_policy_loss) and 1.0 <= r.expected_k <= 3.0
    else:
        assert math.isnan(r.par_policy_loss)
    assert abs(sum(r.k_hist) - 1.0) < 1e-6


@pytest.mark.parametrize(
    "variant,k", [("fixed-k", 1), ("fixed-k", 2), ("k-n", None), ("plcql", None)]
)
@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_target_replaces_exactly_k_and_keeps_logged_actions(variant, k, spec):
    up = PLCQLUpdater(_cfg(variant=variant, k=k), spec, seed=3)
    b = random_batch(spec, 256)
    tgt = up.par_target(b)
    n = spec.n_agents
    want = tgt.k if variant == "plcql" else torch.full((256,), k or n)
    want = torch.where(b.has_next, want, torch.full_like(want, n))
    assert torch.equal(tgt.mask.sum(1), want)
    assert ((tgt.k >= 1) & (tgt.k <= n)).all()
    logged = (
        b.next_actions
        if not spec.discrete
        else torch.nn.functional.one_hot(b.next_actions, spec.n_actions_max).float()
    )
    keep = ~tgt.mask
    assert torch.equal(tgt.a_next[keep], logged[keep])  # bit for bit
    assert not tgt.y.requires_grad  # targets are never differentiated


def test_discrete_target_respects_next_legal_actions():
    up = PLCQLUpdater(_cfg(variant="k-n"), DSPEC, seed=0)
    b = random_batch(DSPEC, 512)
    legal = torch.rand(512, 3, 5, generator=torch.Generator().manual_seed(1)) < 0.5
    legal[..., 0] = True
    b = type(b)(**{**b.__dict__, "next_legal": legal})
    a = up.par_target(b).a_next.argmax(-1)
    assert torch.gather(legal, 2, a[..., None]).all()


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_gradients_only_reach_their_own_optimiser(spec):
    """Each backward pass leaves gradients only on the parameters its optimiser steps."""
    # no clipping here: it rescales a finished step's gradients in place, which this
    # check would mistake for a leak (clipping has its own test)
    up = PLCQLUpdater(_cfg(variant="plcql", policy_delay=1, max_grad_norm=None), spec, seed=0)
    groups = {
        "critic": set(map(id, up.nets.critic.parameters())),
        "actor": set(map(id, up.nets.actor.parameters())),
        "par": set(map(id, up.nets.par.parameters())),
    }
    everything = [p for p in up.nets.parameters()]
    seen = []

    last = {id(p): None for p in everything}

    def hook(params):
        ids = set(map(id, params))
        name = next(k for k, v in groups.items() if v == ids)
        seen.append(name)
        for p in everything:
            g = None if p.grad is None else p.grad.detach().clone()
            if id(p) not in ids:  # another network's gradient must not have moved
                prev = last[id(p)]
                moved = g is not None and (prev is None or not torch.equal(prev, g))
                assert not moved, f"{name} step: gradients leaked to other networks"
            last[id(p)] = g

    up.grad_hook = hook
    b = random_batch(spec, 64)
    for _ in range(2):
        up.update(b)
    assert seen[:2] == ["critic", "actor"] and seen.count("par") == 2 * up.cfg.ppo_epochs
    for p in up.nets.critic_target.parameters():
        assert not p.requires_grad


def test_par_losses_do_not_change_critic_or_actor():
    up = PLCQLUpdater(_cfg(variant="plcql"), SPEC, seed=0)
    b = random_batch(SPEC, 64)
    tgt = up.par_target(b)
    before = [
        p.detach().clone() for p in [*up.nets.critic.parameters(), *up.nets.actor.parameters()]
    ]
    from plcql_ray.core.speed.ppo import par_ppo_update

    par_ppo_update(
        up.nets.par,
        up.par_opt,
        b.next_state,
        tgt.k,
        tgt.logp_old,
        torch.randn(64),
        b.has_next,
        up.cfg,
    )
    after = [*up.nets.critic.parameters(), *up.nets.actor.parameters()]
    assert all(torch.equal(x, y) for x, y in zip(before, after))


@pytest.mark.parametrize("variant", ["plcql", "spacql", "cfcql"])
def test_fast_path_equals_the_plain_path(variant):
    cfgs = dict(variant=variant, ensemble_size=None if variant == "cfcql" else 4, penalty_chunk=5)
    fast = PLCQLUpdater(_cfg(**cfgs), SPEC, seed=7)
    ref = PLCQLUpdater(_cfg(**cfgs, implementation="plain"), SPEC, seed=7)
    b = random_batch(SPEC, 48)
    for _ in range(3):
        rf, rr = fast.update(b), ref.update(b)
        mf, mr = rf.metrics(), rr.metrics()
        for name in (
            "losses/critic_td",
            "losses/penalty",
            "losses/actor",
            "q/mean",
            "q/target_mean",
            "par/policy_loss",
        ):
            a, c = mf[name], mr[name]
            assert (math.isnan(a) and math.isnan(c)) or a == pytest.approx(c, rel=1e-4, abs=1e-4)


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
@pytest.mark.parametrize("norm", ["dataset", "batch"])
@pytest.mark.parametrize("agents", ["all", 1, 2], ids=["exact", "sampled", "sampled-m2"])
def test_shared_state_block_gives_the_critic_the_same_gradient(spec, norm, agents):
    """The fast path computes the critic's state block once and lets the TD step and
    every penalty chunk read it; the plain path evaluates every counterfactual joint
    action through the critic's forward. The critic's
    gradient after both backward passes must be the same, parameter by parameter
    (BatchNorm's scale and shift and the first layer included). Each chunk's part of
    the block's gradient is added into the batch's (m = 2: a chunk holds some
    transitions twice, in two agents' rows)."""
    grads = {}
    b = random_batch(spec, 40)
    for ref in (False, True):
        cfg = _cfg(
            penalty_chunk=7,
            input_norm=norm,
            penalty_agents=agents,
            alpha=2.0,
            implementation="plain" if ref else "fast",
        )
        up = PLCQLUpdater(cfg, spec, seed=4)
        got = []
        up.grad_hook = lambda ps, got=got, up=up: (
            got.append(
                {
                    n: p.grad.clone()
                    for n, p in up.nets.critic.named_parameters()
                    if p.grad is not None
                }
            )
            if not got
            else None
        )
        up.update(b)
        grads[ref] = got[0]
    assert set(grads[False]) == set(grads[True])
    assert {"w_s", "b1"} <= set(grads[False])
    if norm == "batch":
        assert "bn_s_weight" in grads[False]
    for name, g in grads[False].items():
        assert g.abs().sum() > 0, name
        torch.testing.assert_close(
            g, grads[True][name], rtol=1e-4, atol=1e-5, msg=lambda m, name=name: f"{name}: {m}"
        )


def test_penalty_chunking_does_not_change_results():
    """Chunked backward passes add up to the unchunked critic gradient."""
    grads = {}
    b = random_batch(SPEC, 50)
    for chunk in (3, 1000):
        up = PLCQLUpdater(_cfg(penalty_chunk=chunk), SPEC, seed=2)
        got = []
        up.grad_hook = lambda ps, got=got: (
            got.append([p.grad.clone() for p in ps]) if not got else None
        )
        r = up.update(b)
        grads[chunk] = (got[0], r.critic_loss)
    assert grads[3][1] == pytest.approx(grads[1000][1], rel=1e-5)
    for ga, gb in zip(grads[3][0], grads[1000][0]):
        torch.testing.assert_close(ga, gb, rtol=1e-4, atol=1e-6)


def test_checkpoint_resume_gives_identical_next_update():
    b = random_batch(SPEC, 64)
    a = PLCQLUpdater(_cfg(), SPEC, seed=11)
    for _ in range(3):
        a.update(b)
    state = a.state_dict()
    expected = a.update(b)
    c = PLCQLUpdater(_cfg(), SPEC, seed=999)
    c.load_state_dict(state)
    got = c.update(b)

    def nan_safe(d):
        return {k: ("nan" if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}

    assert nan_safe(got.metrics()) == nan_safe(expected.metrics())
    assert got.update == expected.update and got.actor_updated == expected.actor_updated


@pytest.mark.parametrize(
    "kw,msg",
    [
        (dict(temperature=0.0), "temperature: must be > 0"),
        (dict(temperature=-1.0), "temperature: must be > 0"),
        (dict(ensemble_size=1), "needs E >= 2"),
        (dict(variant="spacql", ensemble_size=1), "needs E >= 2"),
        (dict(variant="fixed-k", k=0), r"k: must be within 1..n"),
        (dict(variant="fixed-k", k=4), r"k: must be within 1..n"),
        (dict(variant="fixed-k"), "needs k"),
        (dict(variant="plcql", k=2), "only used by variant 'fixed-k'"),
        (dict(variant="cql"), "variant: unknown 'cql'"),
        (dict(cql_sampling="gauss"), "cql_sampling"),
        (dict(cf_weights=(0.5, 0.5)), "cf_weights: expected 3 weights"),
    ],
)
def test_config_validation_errors(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        CoreConfig(**kw).validate(3)


def test_w1_ensemble_of_one_is_allowed():
    CoreConfig(variant="plcql-w1", ensemble_size=1).validate(3)
    CoreConfig(variant="k-n", ensemble_size=1).validate(3)


@pytest.mark.parametrize("sampling", ["uniform", "uniform+policy"])
def test_penalty_against_an_independent_oracle(sampling):
    """xi_c recomputed row by row: every counterfactual joint action is built explicitly,
    evaluated with the plain concatenated-input critic, and the logsumexp with its
    importance correction assembled here, sharing no loss code with the update."""
    import numpy as np

    cfg = _cfg(variant="k-n", alpha=0.7, cql_samples=3, cql_sampling=sampling, penalty_chunk=3)
    up = PLCQLUpdater(cfg, SPEC, seed=0)
    b = random_batch(SPEC, 8)
    fast = float(
        up.path.penalty.backward(b, b.actions, "float32", False, torch.Generator().manual_seed(5))
    )
    cand, logd = up.path.penalty.candidates(b, torch.Generator().manual_seed(5))  # the same draws
    n, B, X = cand.shape[0], b.size, cand.shape[2]
    logd = logd.expand(n, B, X) if torch.is_tensor(logd) else torch.zeros(n, B, X)
    critic, lam = up.nets.critic, np.full(n, 1 / n)
    total = 0.0
    with torch.no_grad():
        for j in range(cfg.ensemble):
            for t in range(B):
                for i in range(n):
                    vals = []
                    for m in range(X):
                        joint = b.actions[t].clone()
                        joint[i] = cand[i, t, m]
                        q = concatenated_forward(critic, b.state[t : t + 1], joint[None])[j, 0]
                        vals.append(float(q) - float(logd[i, t, m]))
                    total += lam[i] * float(np.log(np.sum(np.exp(vals))))  # LSE_i, T = 1
    assert fast == pytest.approx(total / B, rel=1e-4)


@pytest.mark.parametrize("actor_agents", ["all", 1])
def test_actor_saturation_metric_counts_components_at_a_bound(actor_agents):
    """actor/saturation: the fraction of the actors' true action components with
    |tanh| >= 0.98 on the update's batch (before the actor step), against NumPy; NaN on
    updates without an actor step."""
    import numpy as np

    up = PLCQLUpdater(_cfg(variant="k-n", policy_delay=2, actor_agents=actor_agents), SPEC, seed=3)
    with torch.no_grad():  # a wide output layer: some components at the bounds, not all
        up.nets.actor.net.layers[-1].weight.mul_(2000.0)
    b = random_batch(SPEC, 64)
    assert math.isnan(up.update(b).metrics()["actor/saturation"])  # no actor step
    with torch.no_grad():
        _, pre = up.nets.actor(b.obs)
    t = np.abs(np.tanh(pre.numpy()))
    mask = up.act_mask.numpy().astype(bool)  # (n, A) true dims
    want = float((t >= 0.98)[:, mask].mean())
    assert 0.05 < want < 0.95
    got = up.update(b).metrics()["actor/saturation"]
    assert got == pytest.approx(want, abs=1e-6)


@pytest.mark.parametrize("actor_agents", ["all", 1])
@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_behaviour_regularised_actor_moves_toward_the_data(spec, actor_agents):
    """actor_bc > 0 (the named variant outside Algorithm 1): on a fixed batch the actors
    come closer to the data's actions than the paper's actor does from the same start
    (continuous: squared distance on the tanh scale; discrete: the data's NLL)."""
    from plcql_ray.core import losses
    from plcql_ray.core.batch import Batch

    b = random_batch(spec, 128, seed=5)
    # a behaviour the actors can represent: each agent's action a function of its obs
    if spec.discrete:
        act = b.obs[..., : spec.n_actions_max].argmax(-1)
    else:
        low, high, mask = spec.bounds()
        act = (low + 0.5 * (torch.tanh(b.obs[..., : spec.act_dim]) + 1) * (high - low)) * mask
    b = Batch(**{**b.__dict__, "actions": act})

    def distance(up):
        with torch.no_grad():
            if spec.discrete:
                logp = torch.log_softmax(up.nets.actor(b.obs, b.legal), -1)
                return float(-logp.gather(-1, b.actions.unsqueeze(-1)).mean())
            _, pre = up.nets.actor(b.obs)
            data = losses.unit_actions(b.actions, up.low, up.high, up.act_mask)
            return float(
                ((torch.tanh(pre) - data) ** 2 * up.act_mask).sum() / (b.size * up.act_mask.sum())
            )

    ends = {}
    for bc in (0.0, 10.0):
        up = PLCQLUpdater(
            _cfg(
                variant="k-n", policy_delay=1, actor_lr=3e-3, actor_bc=bc, actor_agents=actor_agents
            ),
            spec,
            seed=2,
        )
        start = distance(up)
        for _ in range(60):
            up.update(b)
        ends[bc] = distance(up)
    assert ends[10.0] < 0.7 * start and ends[10.0] < 0.7 * ends[0.0], (start, ends)


def test_actor_bc_must_be_non_negative():
    with pytest.raises(ConfigError, match="actor_bc: must be >= 0"):
        _cfg(actor_bc=-1.0).validate()
