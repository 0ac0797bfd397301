"""PAR invariants, property-tested over many random draws."""

from __future__ import annotations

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
