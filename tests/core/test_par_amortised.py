"""The PAR step's amortisation options (``par_every``, ``par_rows``): off, the update is
Algorithm 1's, number for number; on, the period and the subsample are what the step
sees."""

from __future__ import annotations

import math

import pytest
import torch

from plcql_ray.core.batch import random_batch
from plcql_ray.core.config import ConfigError, CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

SPEC = AgentSpec.continuous(3, 12, 4, 2, low=-1.0, high=1.0)
SMALL = dict(critic_hidden=(16, 16), actor_hidden=(16,), par_hidden=(16,), ensemble_size=4)


def _run(updates=8, **kw):
    up = PLCQLUpdater(CoreConfig(**SMALL, **kw), SPEC, seed=0)
    g = torch.Generator().manual_seed(1)
    out = [up.update(random_batch(SPEC, 64, seed=g)).metrics() for _ in range(updates)]
    return up, out


def _same(a, b):
    return all(
        (math.isnan(x) and math.isnan(y)) or x == y
        for ra, rb in zip(a, b)
        for k, x in ra.items()
        if not k.startswith("perf/")
        for y in [rb[k]]
    )


@pytest.mark.parametrize("implementation", ["fast", "plain"])
def test_a_subsample_of_every_row_is_algorithm_1_number_for_number(implementation):
    ref_up, ref = _run(implementation=implementation)
    for kw in (dict(par_rows=64), dict(par_rows=1000), dict(par_every=1, par_rows=0)):
        up, got = _run(implementation=implementation, **kw)
        assert _same(ref, got), kw
        for x, y in zip(ref_up.nets.parameters(), up.nets.parameters()):
            assert torch.equal(x, y)


def test_the_step_runs_every_par_every_updates_after_the_warm_up():
    up = PLCQLUpdater(CoreConfig(**SMALL, par_warmup=2, par_every=3), SPEC, seed=0)
    g = torch.Generator().manual_seed(1)
    stepped = []
    for u in range(11):
        before = [p.clone() for p in up.nets.par.parameters()]
        r = up.update(random_batch(SPEC, 64, seed=g)).metrics()
        moved = any(not torch.equal(x, p) for x, p in zip(before, up.nets.par.parameters()))
        assert moved == (not math.isnan(r["par/policy_loss"])), u
        if moved:
            stepped.append(u)
    assert stepped == [2, 5, 8]


@pytest.mark.parametrize("implementation", ["fast", "plain"])
def test_the_step_sees_par_rows_distinct_rows_of_the_batch(implementation):
    up = PLCQLUpdater(CoreConfig(**SMALL, par_rows=16, implementation=implementation), SPEC, seed=0)
    seen = []
    real = up.path.par_step

    def recording(context, k, logp_old, r_par, valid, order, step):
        seen.append((context.clone(), k.clone(), r_par.clone()))
        return real(context, k, logp_old, r_par, valid, order, step)

    up.path.par_step = recording
    b = random_batch(SPEC, 64, seed=3)
    for _ in range(3):
        up.update(b)
    assert len(seen) == 3
    for context, k, r_par in seen:
        assert context.shape == (16, 12) and k.shape == (16,) and r_par.shape == (16,)
        # each row is one of the batch's next states, none twice
        match = (context[:, None] == b.next_state[None]).all(-1)  # (16, 64)
        assert torch.all(match.sum(1) == 1) and match.any(0).sum() == 16
    assert not torch.equal(seen[0][0], seen[1][0])  # a fresh draw every step


@pytest.mark.parametrize(
    "kw,msg", [(dict(par_every=0), "par_every: must be >= 1"), (dict(par_rows=-1), "par_rows")]
)
def test_amortisation_fields_are_validated(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        CoreConfig(**kw).validate(3)


def test_the_warm_up_draws_the_fixed_k_it_is_given_then_pi_pars():
    """``par_warmup_k: 1``: every target of the warm-up replaces one agent, whatever
    pi_par would draw; from the warm-up's end the draws are pi_par's again (several k),
    and the RNG stream is the same as without the option."""
    kw = dict(par_warmup=4, implementation="plain")
    up, out = _run(updates=8, par_warmup_k=1, **kw)
    # (rows without a logged next action replace every agent, whatever the draw)
    assert all(r["par/k_frac_2"] == 0.0 and r["par/k_frac_1"] > 0.9 for r in out[:4])
    assert all(r["par/k_frac_2"] > 0.1 for r in out[4:])  # pi_par's near-uniform draws
    assert all(math.isnan(r["par/policy_loss"]) for r in out[:4])
    ref_up, ref = _run(updates=8, **kw)
    assert all(r["par/k_frac_2"] > 0.1 for r in ref[:4])
    assert torch.equal(up.gen.get_state(), ref_up.gen.get_state())
    with pytest.raises(ConfigError, match="par_warmup_k: expected 0"):
        CoreConfig(par_warmup_k=4).validate(3, False)


def test_pi_par_starts_with_the_k1_share_it_is_given():
    """``par_start_k1: 0.8``: the first draws put 0.8 on k = 1 and 0.05 on each other k of
    n = 5 (measured from 20,000 draws); 0 is the near-uniform start."""
    spec = AgentSpec.continuous(5, 12, 4, 2, low=-1.0, high=1.0)
    b = random_batch(spec, 20_000, seed=3)
    for share, want in ((0.8, [0.8, 0.05, 0.05, 0.05, 0.05]), (0.0, [0.2] * 5)):
        up = PLCQLUpdater(CoreConfig(**SMALL, par_start_k1=share), spec, seed=0)
        k = up.cfg.method.draw_k(up, b).k
        freq = torch.bincount(k - 1, minlength=5).float() / len(k)
        assert torch.allclose(freq, torch.tensor(want), atol=0.015), freq
    with pytest.raises(ConfigError, match="par_start_k1: must be within"):
        CoreConfig(par_start_k1=1.0).validate(3, False)
