"""``input_norm: batch``: the critic normalises each call's rows as CFCQL's input
BatchNorm1d does in training mode, without materialising counterfactual rows."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.nn import functional as F

from plcql_ray.core.batch import random_batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import QEnsemble
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

E, S, n, A, H = 3, 7, 3, 2, (16, 8)


def _q(batch: bool = True) -> QEnsemble:
    torch.manual_seed(0)
    q = QEnsemble(E, S, n, A, H)
    q.batch_stats = batch
    # dataset statistics far from the batches', so using the wrong ones shows
    q.state_norm.set(torch.full((S,), 3.0), torch.full((S,), 0.2))
    q.action_norm.set(torch.full((n, A), -2.0), torch.full((n, A), 0.3))
    return q


def _bn_reference(q: QEnsemble, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """torch's own BatchNorm1d (training mode, no affine) on the concatenated input, then
    the critic's layers: what CFCQL's critic computes for one call. -> (E, R)."""
    x = torch.cat([s, a.reshape(a.shape[0], -1)], dim=1)
    bn = nn.BatchNorm1d(x.shape[1], affine=False, eps=1e-5).train()
    x = bn(x)
    w1 = torch.cat([q.w_s, q.w_a.reshape(E, -1, q.w_a.shape[-1])], dim=1)
    h = torch.baddbmm(q.b1, x.unsqueeze(0).expand(E, -1, -1), w1)
    for layer in q.layers:
        h = layer(F.relu(h))
    return h.squeeze(-1)


def _materialise(s, a, cand):
    """Every counterfactual row of ``counterfactual(s, a, cand)``: (n B X, S), (n B X, n, A)."""
    nn_, B, X, _ = cand.shape
    joint = a[None, :, None].expand(nn_, B, X, n, A).clone()
    idx = torch.arange(nn_)
    joint[idx, :, :, idx] = cand
    return s[None, :, None].expand(nn_, B, X, S).reshape(-1, S), joint.reshape(-1, n, A)


def test_forward_is_batchnorm_over_the_calls_rows():
    q = _q()
    s, a = torch.randn(20, S) * 2 + 1, torch.rand(20, n, A)
    torch.testing.assert_close(q(s, a), _bn_reference(q, s, a), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(q(s, a), q.naive_forward(s, a), rtol=1e-4, atol=1e-4)
    # a different batch of the same rows plus others normalises differently
    s2, a2 = torch.cat([s, s * 3]), torch.cat([a, a - 1])
    assert not torch.allclose(q(s2, a2)[:, :20], q(s, a), atol=1e-3)


def test_counterfactual_statistics_are_those_of_every_materialised_row():
    q = _q()
    B, X = 9, 4
    s, a = torch.randn(B, S), torch.rand(B, n, A)
    cand = (torch.rand(n, B, X, A) * 2 - 1).requires_grad_(True)
    got = q.counterfactual(s, a, cand)  # (E, n, B, X)
    s_rows, a_rows = _materialise(s, a, cand.detach())
    want = _bn_reference(q, s_rows, a_rows).reshape(E, n, B, X)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    # gradients flow through the statistics exactly as through BatchNorm's
    got.sum().backward()
    g_fast = cand.grad.clone()
    c2 = cand.detach().clone().requires_grad_(True)
    s_rows, _ = _materialise(s, a, c2.detach())
    joint = a[None, :, None].expand(n, B, X, n, A).clone()
    idx = torch.arange(n)
    joint[idx, :, :, idx] = c2
    _bn_reference(q, s_rows, joint.reshape(-1, n, A)).sum().backward()
    torch.testing.assert_close(g_fast, c2.grad, rtol=1e-4, atol=1e-5)


def test_counterfactual_rows_statistics_are_those_of_every_row():
    q = _q()
    R, X = 5, 3
    s_rows, a_rows = torch.randn(n, R, S), torch.rand(n, R, n, A)
    cand = torch.rand(n, R, X, A) * 2 - 1
    got = q.counterfactual_rows(s_rows, a_rows, cand)  # (E, n, R, X)
    joint = a_rows[:, :, None].expand(n, R, X, n, A).clone()
    for i in range(n):
        joint[i, :, :, i] = cand[i]
    s_all = s_rows[:, :, None].expand(n, R, X, S).reshape(-1, S)
    want = _bn_reference(q, s_all, joint.reshape(-1, n, A)).reshape(E, n, R, X)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def test_eval_mode_and_dataset_mode_use_the_dataset_statistics():
    s, a = torch.randn(6, S), torch.rand(6, n, A)
    fixed = _q(batch=False)(s, a)
    q = _q()
    assert not torch.allclose(q(s, a), fixed)
    q.eval()
    torch.testing.assert_close(q(s, a), fixed)


def test_one_hot_actions_keep_the_identity_and_states_use_batch_statistics():
    torch.manual_seed(0)
    K = 4
    q = QEnsemble(E, S, n, K, H)
    q.batch_stats, q.batch_action_stats = True, False
    s = torch.randn(8, S) * 2 + 1
    a = F.one_hot(torch.randint(0, K, (8, n)), K).float()
    x_s = nn.BatchNorm1d(S, affine=False).train()(s)  # states: batch statistics
    q_ref = QEnsemble(E, S, n, K, H)  # fixed identity normalisation on pre-normed states
    q_ref.load_state_dict(q.state_dict())
    torch.testing.assert_close(q(s, a), q_ref(x_s, a), rtol=1e-4, atol=1e-4)
    got = q.counterfactual_onehot(s, a)
    torch.testing.assert_close(got, q_ref.counterfactual_onehot(x_s, a), rtol=1e-4, atol=1e-4)


SPEC = AgentSpec.continuous(3, 12, 4, 2, low=-1.0, high=1.0)
SMALL = dict(critic_hidden=(16, 16), actor_hidden=(16,), par_hidden=(16,), ensemble_size=4,
             input_norm="batch")


@pytest.mark.parametrize("sampled", [False, True], ids=["exact", "sampled"])
def test_penalty_chunks_share_the_whole_calls_statistics(sampled):
    # CFCQL evaluates the penalty's rows in one call; chunking must not change it
    b = random_batch(SPEC, 50)
    grads = {}
    for chunk in (3, 10_000):
        kw = dict(penalty_agents=2) if sampled else {}
        up = PLCQLUpdater(CoreConfig(**SMALL, penalty_chunk=chunk, **kw), SPEC, seed=2)
        assert up.nets.critic.uses_batch_stats and up.nets.critic_target.batch_stats
        got = []
        up.grad_hook = lambda ps, got=got: got.append([p.grad.clone() for p in ps]) \
            if not got else None
        r = up.update(b)
        grads[chunk] = (got[0], r.critic_loss)
    assert grads[3][1] == pytest.approx(grads[10_000][1], rel=1e-5)
    for ga, gb in zip(grads[3][0], grads[10_000][0]):
        torch.testing.assert_close(ga, gb, rtol=1e-4, atol=1e-6)


def test_row_statistics_leave_out_padding_slots():
    q = _q()
    R, X = 6, 2
    s_rows, a_rows = torch.randn(n, R, S), torch.rand(n, R, n, A)
    cand = torch.rand(n, R, X, A) * 2 - 1
    valid = torch.ones(n, R, dtype=torch.bool)
    valid[0, 4:] = valid[2, 5:] = False  # padding slots (weight 0 in the estimators)
    st = q.stats_rows(s_rows, a_rows, cand, valid)
    joint = a_rows[:, :, None].expand(n, R, X, n, A).clone()
    for i in range(n):
        joint[i, :, :, i] = cand[i]
    keep = valid[:, :, None].expand(n, R, X).reshape(-1)
    s_all = s_rows[:, :, None].expand(n, R, X, S).reshape(-1, S)[keep]
    a_all = joint.reshape(-1, n, A)[keep]
    want = q.stats_joint(s_all, a_all)  # plain statistics of the real rows only
    for got_t, want_t in zip(st, want):
        torch.testing.assert_close(got_t, want_t, rtol=1e-5, atol=1e-5)
