"""Every loss and target against hand-computed or NumPy reference values."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from plcql_ray.core import losses


def t(x):
    return torch.tensor(x, dtype=torch.float32)


def np_lse(x, axis):
    m = np.max(x, axis=axis, keepdims=True)
    return (m + np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True))).squeeze(axis)


def test_td_target_hand_computed():
    # Y = r + 0.9 * (1 - done) * min_j Q_j
    y = losses.td_target(t([1.0, 2.0]), t([0.0, 1.0]), t([[3.0, 5.0], [4.0, -1.0]]), 0.9)
    np.testing.assert_allclose(y.numpy(), [1.0 + 0.9 * 3.0, 2.0], rtol=1e-6)


def test_spacql_target_weights_sum_to_one_and_match_numpy():
    rng = np.random.default_rng(0)
    n, E, B = 4, 5, 7
    q = rng.normal(size=(n, E, B)).astype(np.float32)
    r = rng.normal(size=B).astype(np.float32)
    term = (rng.random(B) < 0.3).astype(np.float32)
    y, w = losses.spacql_target(t(r), t(term), t(q), 0.95, eps=1e-6)
    np.testing.assert_allclose(w.sum(1).numpy(), np.ones(B), rtol=1e-5)
    u = q.std(axis=1)  # (n, B), population std
    inv = 1 / (u + 1e-6)
    w_ref = (inv / inv.sum(0)).T
    y_ref = r + 0.95 * (1 - term) * (w_ref * q.min(axis=1).T).sum(1)
    np.testing.assert_allclose(w.numpy(), w_ref, rtol=1e-5)
    np.testing.assert_allclose(y.numpy(), y_ref, rtol=1e-5)


def test_spacql_weights_favour_low_uncertainty():
    q = t([[[0.0], [0.0]], [[-1.0], [1.0]]])  # k=1: no spread, k=2: spread 1
    _, w = losses.spacql_target(t([0.0]), t([0.0]), q, 1.0, eps=1e-3)
    assert w[0, 0] > 0.99 and w[0, 1] < 0.01


def test_critic_td_loss_sums_members_means_batch():
    q = t([[1.0, 2.0], [0.0, 4.0]])
    y = t([1.0, 1.0])
    # member 0: (0 + 1)/2 = 0.5; member 1: (1 + 9)/2 = 5 -> 5.5
    assert losses.critic_td_loss(q, y).item() == pytest.approx(5.5)


def test_cf_logsumexp_matches_numpy():
    rng = np.random.default_rng(1)
    E, n, B, M = 3, 2, 4, 5
    q = rng.normal(size=(E, n, B, M)).astype(np.float32)
    logd = rng.normal(size=(n, B, M)).astype(np.float32)
    lam = np.array([0.25, 0.75], np.float32)
    temp = 0.7
    got = losses.cf_logsumexp(t(q), t(logd), t(lam), temp).numpy()
    ref = (temp * np_lse((q - logd) / temp, axis=-1) * lam[None, :, None]).sum(1)
    np.testing.assert_allclose(got, ref, rtol=1e-5)


def test_cf_logsumexp_uniform_density_hand_computed():
    # two samples with Q = 0 and log density log(1/2) each: log(2 * exp(log 2)) = log 4
    q = torch.zeros(1, 1, 1, 2)
    got = losses.cf_logsumexp(q, float(np.log(0.5)), t([1.0]))
    assert got.item() == pytest.approx(np.log(4.0), rel=1e-6)


def test_cf_expectation_is_weighted_mean():
    q = t([[[[1.0, 3.0]], [[10.0, 20.0]]]])  # (E=1, n=2, B=1, M=2)
    got = losses.cf_expectation(q, t([0.5, 0.5]))
    assert got.item() == pytest.approx(0.5 * 2.0 + 0.5 * 15.0)


def test_discrete_logsumexp_respects_legal_mask():
    q = t([[[[1.0, 2.0, 100.0]]]])  # (E, n=1, B=1, K=3); action 2 illegal
    legal = torch.tensor([[[True, True, False]]])
    got = losses.cf_logsumexp_discrete(q, legal, t([1.0]))
    assert got.item() == pytest.approx(np.log(np.exp(1) + np.exp(2)), rel=1e-6)
    none_legal = torch.zeros(1, 1, 3, dtype=torch.bool)  # treated as all legal, finite
    assert torch.isfinite(losses.cf_logsumexp_discrete(q, none_legal, t([1.0]))).all()


def test_actor_loss_continuous_cfcql_regulariser():
    q1 = t([[1.0, 3.0], [5.0, 7.0]])  # (n=2, B=2): mean 4
    # (B=2, n=2, A=3); agent 1 has two true dims, its third (padding) must not count
    pre = t([[[0.5, -1.0, 2.0], [1.0, 0.0, 3.0]], [[0.0, 1.0, -2.0], [-1.0, 2.0, 9.0]]])
    mask = t([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    th2 = np.tanh
    agent0 = np.mean(
        [th2(0.5) ** 2, th2(-1.0) ** 2, th2(2.0) ** 2, th2(0.0) ** 2, th2(1.0) ** 2, th2(-2.0) ** 2]
    )
    agent1 = np.mean([th2(1.0) ** 2, th2(0.0) ** 2, th2(-1.0) ** 2, th2(2.0) ** 2])
    got = losses.actor_loss_continuous(q1, pre, mask, reg=0.1).item()
    assert got == pytest.approx(-4.0 + 0.1 * (agent0 + agent1), rel=1e-6)
    # on the pre-tanh values instead: unbounded, so it holds the actor off saturation
    pre0 = np.mean([0.25, 1.0, 4.0, 0.0, 1.0, 4.0])
    pre1 = np.mean([1.0, 0.0, 1.0, 4.0])
    got = losses.actor_loss_continuous(q1, pre, mask, reg=0.1, on="pre-tanh").item()
    assert got == pytest.approx(-4.0 + 0.1 * (pre0 + pre1), rel=1e-6)


def test_actor_loss_discrete_exact_expectation_and_entropy():
    logits = torch.log(t([[[0.25, 0.75, 0.0]]]))  # third action illegal (-inf)
    q = t([[[4.0, 8.0, 1000.0]]])
    loss, ent = losses.actor_loss_discrete(logits, q, entropy_coef=0.5)
    ev = 0.25 * 4 + 0.75 * 8
    h = -(0.25 * np.log(0.25) + 0.75 * np.log(0.75))
    assert ent.item() == pytest.approx(h, rel=1e-5)
    assert loss.item() == pytest.approx(-ev - 0.5 * h, rel=1e-5)


def test_uncertainty_weight_and_bandit_reward():
    u = t([0.0, 1.0, 1e6])
    w = losses.uncertainty_weight(u, temperature=2.0)
    np.testing.assert_allclose(w.numpy(), [1.0, 1 / (1 + np.exp(2.0)) + 0.5, 0.5], rtol=1e-6)
    q1 = t([2.0, 2.0, 2.0])
    np.testing.assert_allclose(losses.bandit_reward(q1, u, 2.0).numpy(), 2.0 * w.numpy(), rtol=1e-6)
    np.testing.assert_allclose(losses.bandit_reward(q1, u, 2.0, weighted=False).numpy(), q1.numpy())


def test_bandit_reward_sign_under_uncertainty():
    # T = 1, u = 0 (certain) or 2 (uncertain): w = 1 and sigmoid(-2) + 0.5 = 0.6192
    u = t([0.0, 2.0])
    w = 1 / (1 + np.exp(2.0)) + 0.5
    pos, neg = t([10.0, 10.0]), t([-10.0, -10.0])
    paper_pos = losses.bandit_reward(pos, u, 1.0, form="paper").numpy()
    paper_neg = losses.bandit_reward(neg, u, 1.0, form="paper").numpy()
    aware_pos = losses.bandit_reward(pos, u, 1.0, form="sign-aware").numpy()
    aware_neg = losses.bandit_reward(neg, u, 1.0, form="sign-aware").numpy()
    np.testing.assert_allclose(paper_pos, [10.0, 10.0 * w], rtol=1e-6)
    np.testing.assert_allclose(paper_neg, [-10.0, -10.0 * w], rtol=1e-6)  # -6.19 > -10
    np.testing.assert_allclose(aware_pos, [10.0, 10.0 * w], rtol=1e-6)  # = paper for Q >= 0
    np.testing.assert_allclose(aware_neg, [-10.0, -10.0 - 10.0 * (1 - w)], rtol=1e-6)  # -13.8
    # the defect and its fix: for Q_1 < 0, uncertainty raises the paper's reward ...
    assert paper_neg[1] > paper_neg[0]
    # ... and lowers the sign-aware one, as it does for Q_1 > 0 under both
    assert aware_neg[1] < aware_neg[0] and aware_pos[1] < aware_pos[0]
    with pytest.raises(ValueError, match="bandit_reward"):
        losses.bandit_reward(pos, u, 1.0, form="other")


def test_lower_confidence_bandit_reward_is_the_ensembles_mean_minus_beta_spreads():
    # ensemble of 4 at two targets: the same mean 1.0, spreads 0 and 0.5
    q = t([[1.0, 0.5], [1.0, 1.5], [1.0, 0.5], [1.0, 1.5]])
    u = q.std(dim=0, unbiased=False)
    r = losses.bandit_reward(q[0], u, 7.0, form="lower-confidence", q_mean=q.mean(0), beta=3.0)
    np.testing.assert_allclose(r.numpy(), [1.0, 1.0 - 3.0 * 0.5], rtol=1e-6)
    # Q_1 and the temperature play no part; w = 1 (weighted=False) changes nothing
    r1 = losses.bandit_reward(
        q[1], u, 1.0, weighted=False, form="lower-confidence", q_mean=q.mean(0), beta=3.0
    )
    np.testing.assert_allclose(r1.numpy(), r.numpy())
    with pytest.raises(ValueError, match="ensemble mean"):
        losses.bandit_reward(q[0], u, 1.0, form="lower-confidence")


def test_ppo_clip_upper_edge_positive_advantage():
    # rho = e^0.5 ~ 1.65 > 1.2 with A > 0: clipped at 1.2 * A, no gradient
    lp_new = t([0.5]).requires_grad_()
    loss, frac = losses.ppo_clip_loss(lp_new, t([0.0]), t([2.0]), clip=0.2)
    assert loss.item() == pytest.approx(-1.2 * 2.0)
    assert frac.item() == 1.0
    loss.backward()
    assert lp_new.grad.item() == 0.0


def test_ppo_clip_lower_edge_negative_advantage():
    # rho = e^-0.5 ~ 0.61 < 0.8 with A < 0: min(rho A, 0.8 A) = 0.8 A (clipped), no gradient
    lp_new = t([-0.5]).requires_grad_()
    loss, _ = losses.ppo_clip_loss(lp_new, t([0.0]), t([-1.0]), clip=0.2)
    assert loss.item() == pytest.approx(0.8)
    loss.backward()
    assert lp_new.grad.item() == 0.0


def test_ppo_unclipped_side_keeps_gradient():
    # rho < 1 - eps but A > 0: min picks rho * A (unclipped), gradient = -rho * A
    lp_new = t([-0.5]).requires_grad_()
    loss, _ = losses.ppo_clip_loss(lp_new, t([0.0]), t([1.0]), clip=0.2)
    assert loss.item() == pytest.approx(-np.exp(-0.5), rel=1e-6)
    loss.backward()
    assert lp_new.grad.item() == pytest.approx(-np.exp(-0.5), rel=1e-6)


def test_ppo_mask_excludes_rows():
    loss, _ = losses.ppo_clip_loss(
        t([0.0, 0.0]), t([0.0, 0.0]), t([1.0, 100.0]), 0.2, mask=torch.tensor([True, False])
    )
    assert loss.item() == pytest.approx(-1.0)


def test_value_loss_and_advantage_normalisation():
    assert losses.value_loss(t([1.0, 3.0]), t([0.0, 0.0])).item() == pytest.approx(5.0)
    a = losses.normalise_advantage(
        t([1.0, 2.0, 3.0, 100.0]), torch.tensor([True, True, True, False])
    )
    np.testing.assert_allclose(
        a[:3].numpy(), (np.array([1, 2, 3]) - 2) / np.std([1, 2, 3]), rtol=1e-5
    )


def test_action_saturation_hand_values():
    """Components with |tanh(x)| >= 0.98 (within 1% of the range from a bound) over true
    dims only: agent 0 has 2 true dims, agent 1 one (its second is padding)."""
    x = torch.tensor([[[3.0, -0.1], [-5.0, 9.0]], [[0.0, -2.4], [2.2, 9.0]]])  # (B=2, n=2, A=2)
    mask = torch.tensor([[1.0, 1.0], [1.0, 0.0]])
    # tanh: 3 -> 0.995 (at), -0.1 (no), -5 (at), 0 (no), -2.4 -> 0.984 (at), 2.2 -> 0.976 (no)
    assert float(losses.action_saturation(x, mask)) == pytest.approx(3 / 6)
    assert float(losses.action_saturation(x, mask, margin=0.02)) == pytest.approx(4 / 6)


def test_unit_actions_maps_bounds_to_the_tanh_scale():
    low, high = t([[0.0, -2.0], [1.0, 0.0]]), t([[1.0, 2.0], [3.0, 0.0]])
    mask = t([[1.0, 1.0], [1.0, 0.0]])  # agent 1's second dim is padding (low = high)
    a = t([[[0.0, 2.0], [2.0, 0.0]], [[0.25, -1.0], [3.0, 0.0]]])  # (B=2, n=2, A=2)
    got = losses.unit_actions(a, low, high, mask).numpy()
    np.testing.assert_allclose(
        got, [[[-1.0, 1.0], [0.0, 0.0]], [[-0.5, -0.5], [1.0, 0.0]]], atol=1e-6
    )


def test_behaviour_regularised_continuous_actor_loss_hand_computed():
    q1 = t([[1.0, -3.0], [5.0, 7.0]])  # (n=2, B=2): mean 2.5, mean |q| 4
    pre = t([[[0.5, -1.0], [1.0, 0.0]], [[0.0, 1.0], [-1.0, 2.0]]])  # (B, n, A)
    mask = t([[1.0, 1.0], [1.0, 0.0]])  # agent 1 has one true dim
    data = t([[[0.2, -0.4], [0.9, 0.0]], [[-0.1, 0.3], [-0.5, 0.0]]])
    th = np.tanh
    sq = [
        (th(0.5) - 0.2) ** 2,
        (th(-1.0) + 0.4) ** 2,
        (th(1.0) - 0.9) ** 2,
        (th(0.0) + 0.1) ** 2,
        (th(1.0) - 0.3) ** 2,
        (th(-1.0) + 0.5) ** 2,
    ]
    reg0 = np.mean([th(0.5) ** 2, th(-1.0) ** 2, th(0.0) ** 2, th(1.0) ** 2])
    reg1 = np.mean([th(1.0) ** 2, th(-1.0) ** 2])
    got = losses.actor_loss_continuous(q1, pre, mask, reg=0.1, bc=2.0, data_unit=data).item()
    assert got == pytest.approx(-2.5 / 4.0 + 2.0 * np.mean(sq) + 0.1 * (reg0 + reg1), rel=1e-6)
    # the Q term is scale-free (TD3+BC's normalisation): Q x 10 gives the same loss
    got10 = losses.actor_loss_continuous(10 * q1, pre, mask, reg=0.1, bc=2.0, data_unit=data)
    assert got10.item() == pytest.approx(got, rel=1e-6)
    # bc = 0 is the paper's actor, unnormalised, whatever data_unit says
    assert losses.actor_loss_continuous(
        q1, pre, mask, reg=0.1, bc=0.0, data_unit=data
    ).item() == pytest.approx(losses.actor_loss_continuous(q1, pre, mask, reg=0.1).item())
    with pytest.raises(ValueError, match="data_unit"):
        losses.actor_loss_continuous(q1, pre, mask, bc=1.0)


def test_behaviour_regularised_actor_gradient_points_at_the_data():
    """With the Q term flat, the clone term's gradient moves each tanh output toward the
    data's action; the normaliser gets no gradient (its Q values are treated as fixed)."""
    pre = t([[[0.3, -0.2]]]).requires_grad_(True)  # (B=1, n=1, A=2)
    data = t([[[0.9, -0.9]]])
    q = torch.zeros(1, 1)
    losses.actor_loss_continuous(
        q + 1.0, pre, torch.ones(1, 2), reg=0.0, bc=1.0, data_unit=data
    ).backward()
    g = pre.grad[0, 0].numpy()
    want = 2 * (np.tanh([0.3, -0.2]) - [0.9, -0.9]) * (1 - np.tanh([0.3, -0.2]) ** 2) / 2
    np.testing.assert_allclose(g, want, rtol=1e-5)
    assert g[0] < 0 < g[1]  # descent raises the first output, lowers the second


def test_behaviour_regularised_discrete_actor_loss_hand_computed():
    # (B=2, K=3); row 1's third action illegal, and row 1's data action (2) illegal too
    logits = torch.log(t([[0.2, 0.3, 0.5], [0.25, 0.75, 0.0]]))
    q = t([[2.0, -4.0, 6.0], [4.0, 8.0, 1000.0]])
    data = torch.tensor([1, 2])
    ev = np.array([0.2 * 2 - 0.3 * 4 + 0.5 * 6, 0.25 * 4 + 0.75 * 8])
    h = -np.array(
        [
            0.2 * np.log(0.2) + 0.3 * np.log(0.3) + 0.5 * np.log(0.5),
            0.25 * np.log(0.25) + 0.75 * np.log(0.75),
        ]
    )
    nll = np.array([-np.log(0.3), 0.0])  # the illegal data action is left out
    loss, ent = losses.actor_loss_discrete(logits, q, entropy_coef=0.5, bc=3.0, data_actions=data)
    want = -ev.mean() / np.abs(ev).mean() + 3.0 * nll.mean() - 0.5 * h.mean()
    assert loss.item() == pytest.approx(want, rel=1e-5)
    assert ent.item() == pytest.approx(h.mean(), rel=1e-5)
    # row weights weight every term the same way
    w = t([3.0, 1.0])
    loss_w, _ = losses.actor_loss_discrete(logits, q, 0.5, w, bc=3.0, data_actions=data)
    avg = lambda x: float((x * np.array([3.0, 1.0])).sum() / 4.0)  # noqa: E731
    assert loss_w.item() == pytest.approx(
        -avg(ev) / avg(np.abs(ev)) + 3.0 * avg(nll) - 0.5 * avg(h), rel=1e-5
    )
