"""PAR invariants, property-tested over many random draws."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from plcql_ray.core import par as par_math


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 12), B=st.integers(1, 64), seed=st.integers(0, 2**31 - 1))
def test_subset_mask_exactly_k(n, B, seed):
    g = torch.Generator().manual_seed(seed)
    k = torch.randint(1, n + 1, (B,), generator=g)
    mask = par_math.subset_mask(k, n, g)
    assert mask.shape == (B, n)
    assert torch.equal(mask.sum(1), k)


def test_subset_mask_is_uniform_over_agents():
    g = torch.Generator().manual_seed(0)
    n, B = 5, 20000
    k = torch.full((B,), 2)
    freq = par_math.subset_mask(k, n, g).float().mean(0)
    assert torch.allclose(freq, torch.full((n,), 2 / 5), atol=0.015)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 8), B=st.integers(1, 32), A=st.integers(1, 4), seed=st.integers(0, 2**31 - 1)
)
def test_replace_actions_keeps_logged_bit_for_bit(n, B, A, seed):
    g = torch.Generator().manual_seed(seed)
    logged = torch.randn(B, n, A, generator=g)
    policy = torch.randn(B, n, A, generator=g)
    k = torch.randint(1, n + 1, (B,), generator=g)
    mask = par_math.subset_mask(k, n, g)
    out = par_math.replace_actions(logged, policy, mask)
    assert torch.equal(out[~mask], logged[~mask])
    assert torch.equal(out[mask], policy[mask])
    # exactly k agents differ from the logged action (policy draws are a.s. different)
    assert torch.equal((out != logged).any(-1).sum(1), k)


def test_force_full_replacement_where_no_logged_next_action():
    mask = torch.tensor([[True, False, False], [False, True, False]])
    out = par_math.force_full_replacement(mask, torch.tensor([True, False]))
    assert torch.equal(out, torch.tensor([[True, False, False], [True, True, True]]))


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 10), B=st.integers(1, 32), seed=st.integers(0, 2**31 - 1))
def test_spacql_masks_one_subset_per_k(n, B, seed):
    m = par_math.spacql_masks(B, n, torch.Generator().manual_seed(seed))
    assert m.shape == (n, B, n)
    assert torch.equal(m.sum(-1), torch.arange(1, n + 1).view(n, 1).expand(n, B))


def test_sample_categorical_never_illegal_and_matches_softmax():
    g = torch.Generator().manual_seed(0)
    logits = torch.log(torch.tensor([0.1, 0.2, 0.7, 0.0]))  # last action illegal (-inf)
    x = par_math.sample_categorical(logits.expand(40000, 4), g)
    assert (x != 3).all()
    freq = torch.bincount(x, minlength=4).float() / len(x)
    assert torch.allclose(freq[:3], torch.tensor([0.1, 0.2, 0.7]), atol=0.01)


def test_smoothed_target_actions_stay_in_bounds_and_padding_zero():
    g = torch.Generator().manual_seed(0)
    low = torch.tensor([[0.0, 0.0], [-1.0, 0.0]])
    high = torch.tensor([[1.0, 1.0], [1.0, 0.0]])
    mask = torch.tensor([[1.0, 1.0], [1.0, 0.0]])
    a = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]]).expand(5000, 2, 2)
    out = par_math.smoothed_target_actions(a, low, high, mask, sigma=0.5, clip=0.1, generator=g)
    assert (out >= low).all() and (out <= high).all()
    assert (out[:, 1, 1] == 0).all()
    assert (out - a).abs().max() <= 0.1 * 1.0 + 1e-6  # clip * half-range (max 1)


def _ppo_twins(cfg, S: int, n: int):
    """A PAR policy (seeded), an exact copy, and an Adam for each: the reference step and
    the written-out one start from the same parameters."""
    import copy

    from plcql_ray.core.networks import PARPolicy

    torch.manual_seed(0)
    ref = PARPolicy(S, n, (32, 16), scored=cfg.par_agents == "scored")
    fast = copy.deepcopy(ref)
    return (
        ref,
        fast,
        torch.optim.Adam(ref.parameters(), lr=cfg.par_lr, foreach=True),
        torch.optim.Adam(fast.parameters(), lr=cfg.par_lr, foreach=True),
    )


@pytest.mark.parametrize(
    "entropy,masked,normalise,epochs",
    [(0.0, True, True, 4), (0.05, False, True, 4), (0.01, True, False, 2)],
)
def test_the_written_out_ppo_step_equals_autograd_after_several_updates(
    entropy, masked, normalise, epochs
):
    """par_ppo_update (closed-form gradients, no autograd graph) against
    the plain path's par_ppo_epochs (autograd through the losses): the same parameters and
    optimiser state after 6 updates of 4 epochs, with clipping active (rewards large
    against the advantage scale and a ratio far from 1) and masked rows."""

    from plcql_ray.core.algorithm import par_ppo_epochs
    from plcql_ray.core.config import CoreConfig
    from plcql_ray.core.speed.ppo import par_ppo_update

    cfg = CoreConfig(
        par_entropy=entropy, normalize_advantage=normalise, ppo_epochs=epochs, par_lr=3e-3
    )
    B, S, n = 256, 10, 4
    ref, fast, opt_r, opt_f = _ppo_twins(cfg, S, n)
    clipped = []
    for _ in range(6):
        ctx = torch.randn(B, S)
        with torch.no_grad():
            logits = ref.logits(ctx)
            k = torch.multinomial(torch.softmax(logits, -1), 1)[:, 0] + 1
            logp_old = torch.log_softmax(logits, -1).gather(1, (k - 1)[:, None])[:, 0] - 0.3
        r = 5 * torch.randn(B)
        valid = torch.rand(B) > 0.2 if masked else None
        out_r = par_ppo_epochs(ref, opt_r, ctx, k, logp_old, r, valid, cfg)
        out_f = par_ppo_update(fast, opt_f, ctx, k, logp_old, r, valid, cfg)
        for a, b in zip(out_r, out_f):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        clipped.append(float(out_r[2]))
    assert max(clipped) > 0.05  # the clip was active: its gradient branch is exercised
    for (name, a), b in zip(ref.named_parameters(), fast.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=2e-7, msg=name)
    for sa, sb in zip(opt_r.state.values(), opt_f.state.values()):
        torch.testing.assert_close(sa["exp_avg_sq"], sb["exp_avg_sq"], rtol=1e-4, atol=1e-12)


# ---- par_agents: scored (which agents, a Plackett-Luce draw over agent scores) ----------


def _pl_reference(scores, order, k):
    """The ordered draw's probability by the definition, one row at a time (NumPy)."""
    out = []
    for s, o, kk in zip(scores.tolist(), order.tolist(), k.tolist()):
        if kk == len(s):
            out.append(0.0)
            continue
        left, lp = list(range(len(s))), 0.0
        for j in range(kk):
            w = np.exp(np.array([s[m] for m in left]))
            lp += np.log(np.exp(s[o[j]]) / w.sum())
            left.remove(o[j])
        out.append(lp)
    return np.array(out)


def test_plackett_luce_logp_and_its_closed_form_gradient():
    """log P(ordered first k) against the definition, 0 at k = n, and the closed-form
    gradient against autograd's."""
    torch.manual_seed(0)
    B, n = 64, 5
    scores = torch.randn(B, n, dtype=torch.float64) * 2
    k = torch.randint(1, n + 1, (B,))
    mask, order = par_math.scored_subset(k, scores)
    assert (mask.sum(1) == k).all()
    # the mask is the first k of the order
    first = torch.zeros_like(mask).scatter_(
        1, order, torch.arange(n)[None].expand(B, n) < k[:, None]
    )
    assert torch.equal(first, mask)
    lp = par_math.plackett_luce_logp(scores, order, k)
    np.testing.assert_allclose(lp.numpy(), _pl_reference(scores, order, k), rtol=1e-10)
    assert (lp[k == n] == 0).all()
    s = scores.clone().requires_grad_(True)
    par_math.plackett_luce_logp(s, order, k).sum().backward()
    torch.testing.assert_close(par_math.plackett_luce_grad(scores, order, k), s.grad)


def test_scored_subset_draws_follow_plackett_luce():
    """The Gumbel-top-k draw's subset frequencies match the Plackett-Luce probabilities of
    each 2-subset of 3 agents (the sum over both orders), and equal scores give every
    subset alike (the uniform draw)."""
    g = torch.Generator().manual_seed(1)
    N = 200_000
    s = torch.tensor([1.0, 0.0, -1.0])
    mask, _ = par_math.scored_subset(torch.full((N,), 2), s.expand(N, 3), g)
    w = np.exp(s.numpy())

    def p_ordered(i, j):
        return w[i] / w.sum() * w[j] / (w.sum() - w[i])

    for left_out in range(3):
        i, j = [a for a in range(3) if a != left_out]
        freq = float((~mask[:, left_out]).float().mean())
        assert abs(freq - (p_ordered(i, j) + p_ordered(j, i))) < 0.005
    mask, _ = par_math.scored_subset(torch.full((N,), 1), torch.zeros(N, 3), g)
    np.testing.assert_allclose(mask.float().mean(0).numpy(), 1 / 3, atol=0.005)


def test_the_written_out_ppo_step_equals_autograd_with_scored_agents():
    """par_ppo_update against the autograd reference when the action is (k, the subset):
    the Plackett-Luce term's and the score variance's closed-form gradients included,
    after 6 updates."""

    from plcql_ray.core.algorithm import par_ppo_epochs
    from plcql_ray.core.config import CoreConfig
    from plcql_ray.core.speed.ppo import par_ppo_update

    cfg = CoreConfig(par_lr=3e-3, par_agents="scored", par_score_reg=0.3)
    B, S, n = 256, 10, 4
    ref, fast, opt_r, opt_f = _ppo_twins(cfg, S, n)
    moved = []
    for _ in range(6):
        ctx = torch.randn(B, S)
        with torch.no_grad():
            logits, scores = ref.logits_and_scores(ctx)
            k = torch.multinomial(torch.softmax(logits, -1), 1)[:, 0] + 1
            _, order = par_math.scored_subset(k, scores)
            logp_old = (
                torch.log_softmax(logits, -1).gather(1, (k - 1)[:, None])[:, 0]
                + par_math.plackett_luce_logp(scores, order, k)
                - 0.3
            )
        # the reward prefers subsets without agent 0: the scores must learn it
        r = 5 * torch.randn(B) - 3.0 * (order[:, 0] == 0).float()
        valid = torch.rand(B) > 0.2
        out_r = par_ppo_epochs(ref, opt_r, ctx, k, logp_old, r, valid, cfg, order=order)
        out_f = par_ppo_update(fast, opt_f, ctx, k, logp_old, r, valid, cfg, order=order)
        for a, b in zip(out_r, out_f):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        moved.append(float(ref.policy.net[-1].weight[n:].detach().abs().max()))
    assert moved[-1] > 2 * moved[0]  # the score head was trained, not left at its start
    # atol: Adam divides each gradient by its own running size, so float rounding in a
    # near-zero gradient element moves that weight by a few 1e-7 (it does not grow)
    for (name, a), b in zip(ref.named_parameters(), fast.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=5e-7, msg=name)
