"""PAR invariants, property-tested over many random draws."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from plcql_ray.core import par as P


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 12), B=st.integers(1, 64), seed=st.integers(0, 2**31 - 1))
def test_subset_mask_exactly_k(n, B, seed):
    g = torch.Generator().manual_seed(seed)
    k = torch.randint(1, n + 1, (B,), generator=g)
    mask = P.subset_mask(k, n, g)
    assert mask.shape == (B, n)
    assert torch.equal(mask.sum(1), k)


def test_subset_mask_is_uniform_over_agents():
    g = torch.Generator().manual_seed(0)
    n, B = 5, 20000
    k = torch.full((B,), 2)
    freq = P.subset_mask(k, n, g).float().mean(0)
    assert torch.allclose(freq, torch.full((n,), 2 / 5), atol=0.015)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 8), B=st.integers(1, 32), A=st.integers(1, 4),
       seed=st.integers(0, 2**31 - 1))
def test_replace_actions_keeps_logged_bit_for_bit(n, B, A, seed):
    g = torch.Generator().manual_seed(seed)
    logged = torch.randn(B, n, A, generator=g)
    policy = torch.randn(B, n, A, generator=g)
    k = torch.randint(1, n + 1, (B,), generator=g)
    mask = P.subset_mask(k, n, g)
    out = P.replace_actions(logged, policy, mask)
    assert torch.equal(out[~mask], logged[~mask])
    assert torch.equal(out[mask], policy[mask])
    # exactly k agents differ from the logged action (policy draws are a.s. different)
    assert torch.equal((out != logged).any(-1).sum(1), k)


def test_force_full_replacement_where_no_logged_next_action():
    mask = torch.tensor([[True, False, False], [False, True, False]])
    out = P.force_full_replacement(mask, torch.tensor([True, False]))
    assert torch.equal(out, torch.tensor([[True, False, False], [True, True, True]]))


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 10), B=st.integers(1, 32), seed=st.integers(0, 2**31 - 1))
def test_spacql_masks_one_subset_per_k(n, B, seed):
    m = P.spacql_masks(B, n, torch.Generator().manual_seed(seed))
    assert m.shape == (n, B, n)
    assert torch.equal(m.sum(-1), torch.arange(1, n + 1).view(n, 1).expand(n, B))


def test_sample_categorical_never_illegal_and_matches_softmax():
    g = torch.Generator().manual_seed(0)
    logits = torch.log(torch.tensor([0.1, 0.2, 0.7, 0.0]))  # last action illegal (-inf)
    x = P.sample_categorical(logits.expand(40000, 4), g)
    assert (x != 3).all()
    freq = torch.bincount(x, minlength=4).float() / len(x)
    assert torch.allclose(freq[:3], torch.tensor([0.1, 0.2, 0.7]), atol=0.01)


def test_smoothed_target_actions_stay_in_bounds_and_padding_zero():
    g = torch.Generator().manual_seed(0)
    low = torch.tensor([[0.0, 0.0], [-1.0, 0.0]])
    high = torch.tensor([[1.0, 1.0], [1.0, 0.0]])
    mask = torch.tensor([[1.0, 1.0], [1.0, 0.0]])
    a = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]]).expand(5000, 2, 2)
    out = P.smoothed_target_actions(a, low, high, mask, sigma=0.5, clip=0.1, generator=g)
    assert (out >= low).all() and (out <= high).all()
    assert (out[:, 1, 1] == 0).all()
    assert (out - a).abs().max() <= 0.1 * 1.0 + 1e-6  # clip * half-range (max 1)


@pytest.mark.parametrize("entropy,masked,normalise,epochs",
                         [(0.0, True, True, 4), (0.05, False, True, 4), (0.01, True, False, 2)])
def test_the_written_out_ppo_step_equals_autograd_after_several_updates(entropy, masked,
                                                                        normalise, epochs):
    """par_ppo_update (closed-form gradients, no autograd graph) against
    par_ppo_update_reference (autograd through the losses): the same parameters and
    optimiser state after 6 updates of 4 epochs, with clipping active (rewards large
    against the advantage scale and a ratio far from 1) and masked rows."""
    import copy

    from plcql_ray.core.config import CoreConfig
    from plcql_ray.core.networks import PARPolicy
    from plcql_ray.core.steps import par_ppo_update, par_ppo_update_reference

    torch.manual_seed(0)
    cfg = CoreConfig(par_entropy=entropy, normalize_advantage=normalise, ppo_epochs=epochs,
                     par_lr=3e-3)
    B, S, n = 256, 10, 4
    ref = PARPolicy(S, n, (32, 16))
    fast = copy.deepcopy(ref)
    opt_r = torch.optim.Adam(ref.parameters(), lr=cfg.par_lr, foreach=True)
    opt_f = torch.optim.Adam(fast.parameters(), lr=cfg.par_lr, foreach=True)
    clipped = []
    for _ in range(6):
        ctx = torch.randn(B, S)
        with torch.no_grad():
            logits = ref.logits(ctx)
            k = torch.multinomial(torch.softmax(logits, -1), 1)[:, 0] + 1
            logp_old = torch.log_softmax(logits, -1).gather(1, (k - 1)[:, None])[:, 0] - 0.3
        r = 5 * torch.randn(B)
        valid = torch.rand(B) > 0.2 if masked else None
        out_r = par_ppo_update_reference(ref, opt_r, ctx, k, logp_old, r, valid, cfg)
        out_f = par_ppo_update(fast, opt_f, ctx, k, logp_old, r, valid, cfg)
        for a, b in zip(out_r, out_f):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        clipped.append(float(out_r[2]))
    assert max(clipped) > 0.05  # the clip was active: its gradient branch is exercised
    for (name, a), b in zip(ref.named_parameters(), fast.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=2e-7, msg=name)
    for sa, sb in zip(opt_r.state.values(), opt_f.state.values()):
        torch.testing.assert_close(sa["exp_avg_sq"], sb["exp_avg_sq"], rtol=1e-4, atol=1e-12)
