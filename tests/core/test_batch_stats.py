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
from tests.core.oracles import concatenated_forward

E, S, n, A, H = 3, 7, 3, 2, (16, 8)


def _q(batch: bool = True) -> QEnsemble:
    torch.manual_seed(0)
    q = QEnsemble(E, S, n, A, H, batch_norm=batch)
    if batch:  # BatchNorm's learned scale and shift, away from their initial 1 and 0
        with torch.no_grad():
            for p in (q.bn_s_weight, q.bn_a_weight):
                p.uniform_(0.5, 1.5)
            for p in (q.bn_s_bias, q.bn_a_bias):
                p.uniform_(-0.5, 0.5)
    # dataset statistics far from the batches', so using the wrong ones shows
    q.state_norm.set(torch.full((S,), 3.0), torch.full((S,), 0.2))
    q.action_norm.set(torch.full((n, A), -2.0), torch.full((n, A), 0.3))
    return q


def _bn_reference(q: QEnsemble, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """torch's own BatchNorm1d (training mode, no affine) on the concatenated input, then
    the critic's layers: what CFCQL's critic computes for one call. -> (E, R)."""
    x = torch.cat([s, a.reshape(a.shape[0], -1)], dim=1)
    bn = nn.BatchNorm1d(x.shape[1], eps=1e-5).train()
    with torch.no_grad():
        bn.weight.copy_(torch.cat([q.bn_s_weight, q.bn_a_weight.reshape(-1)]))
        bn.bias.copy_(torch.cat([q.bn_s_bias, q.bn_a_bias.reshape(-1)]))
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
    torch.testing.assert_close(q(s, a), concatenated_forward(q, s, a), rtol=1e-4, atol=1e-4)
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


def _bn_reference_grads(q: QEnsemble, s, a) -> dict[str, torch.Tensor]:
    """Gradients of sum Q on the rows (s, a) through torch's BatchNorm1d (``_bn_reference``)
    with respect to the critic's first layer and BatchNorm's scale and shift."""
    x = torch.cat([s, a.reshape(a.shape[0], -1)], dim=1)
    bn = nn.BatchNorm1d(x.shape[1], eps=1e-5).train()
    with torch.no_grad():
        bn.weight.copy_(torch.cat([q.bn_s_weight, q.bn_a_weight.reshape(-1)]))
        bn.bias.copy_(torch.cat([q.bn_s_bias, q.bn_a_bias.reshape(-1)]))
    w_s, w_a, b1 = (p.detach().clone().requires_grad_(True) for p in (q.w_s, q.w_a, q.b1))
    w1 = torch.cat([w_s, w_a.reshape(E, -1, w_a.shape[-1])], dim=1)
    h = torch.baddbmm(b1, bn(x).unsqueeze(0).expand(E, -1, -1), w1)
    for layer in q.layers:
        h = layer(F.relu(h))
    h.sum().backward()
    return {
        "w_s": w_s.grad,
        "w_a": w_a.grad,
        "b1": b1.grad,
        "bn_s_weight": bn.weight.grad[:S],
        "bn_s_bias": bn.bias.grad[:S],
        "bn_a_weight": bn.weight.grad[S:].reshape(n, A),
        "bn_a_bias": bn.bias.grad[S:].reshape(n, A),
    }


@pytest.mark.parametrize("rows", [False, True])
def test_parameter_gradients_are_batchnorms_and_detach_routes_none(rows):
    """BatchNorm's scale and shift are folded into the first layer's weights and bias; their
    gradients (and the first layer's) must equal those through torch's BatchNorm1d on
    every materialised row, for both counterfactual layouts. ``detach`` (the actor step)
    gives no critic parameter a gradient, BatchNorm's included."""
    q = _q()
    B, X = 6, 3
    if rows:
        s_rows, a_rows = torch.randn(n, B, S) * 2 + 1, torch.rand(n, B, n, A)
        cand = torch.rand(n, B, X, A) * 2 - 1
        q.counterfactual_rows(s_rows, a_rows, cand).sum().backward()
        joint = a_rows[:, :, None].expand(n, B, X, n, A).clone()
        for i in range(n):
            joint[i, :, :, i] = cand[i]
        s_all = s_rows[:, :, None].expand(n, B, X, S).reshape(-1, S)
        want = _bn_reference_grads(q, s_all, joint.reshape(-1, n, A))
    else:
        s, a = torch.randn(B, S) * 2 + 1, torch.rand(B, n, A)
        cand = torch.rand(n, B, X, A) * 2 - 1
        q.counterfactual(s, a, cand).sum().backward()
        want = _bn_reference_grads(q, *_materialise(s, a, cand))
    for name, g in want.items():
        torch.testing.assert_close(
            getattr(q, name).grad, g, rtol=1e-4, atol=1e-4, msg=lambda m, name=name: f"{name}: {m}"
        )
    q.zero_grad(set_to_none=True)
    c = cand.clone().requires_grad_(True)
    if rows:
        q.counterfactual_rows(s_rows, a_rows, c, detach=True).sum().backward()
    else:
        q.counterfactual(s, a, c, detach=True).sum().backward()
    assert c.grad is not None and c.grad.abs().sum() > 0
    assert all(p.grad is None for p in q.parameters())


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


def test_eval_mode_uses_the_dataset_statistics_then_the_learned_affine():
    s, a = torch.randn(6, S), torch.rand(6, n, A)
    q = _q()
    train_q = q(s, a)
    q.eval()
    ref = _q(batch=False)  # the same weights, the dataset normalisation...
    ref.load_state_dict({k: v for k, v in q.state_dict().items() if not k.startswith("bn_")})
    xs = ref.state_norm(s) * q.bn_s_weight + q.bn_s_bias  # ...then the affine
    xa = ref.action_norm(a) * q.bn_a_weight + q.bn_a_bias
    w1 = torch.cat([q.w_s, q.w_a.reshape(E, -1, q.w_a.shape[-1])], dim=1)
    h = torch.baddbmm(
        q.b1, torch.cat([xs, xa.reshape(6, -1)], 1).unsqueeze(0).expand(E, -1, -1), w1
    )
    for layer in q.layers:
        h = layer(F.relu(h))
    torch.testing.assert_close(q(s, a), h.squeeze(-1), rtol=1e-4, atol=1e-4)
    assert not torch.allclose(q(s, a), train_q, atol=1e-3)


def test_one_hot_actions_keep_the_identity_and_states_use_batch_statistics():
    torch.manual_seed(0)
    K = 4
    q = QEnsemble(E, S, n, K, H, batch_norm=True, continuous=False)
    assert not hasattr(q, "bn_a_weight")  # one-hot actions: no normalisation at all
    s = torch.randn(8, S) * 2 + 1
    a = F.one_hot(torch.randint(0, K, (8, n)), K).float()
    x_s = nn.BatchNorm1d(S, affine=False).train()(s)  # states: batch statistics
    q_ref = QEnsemble(E, S, n, K, H)  # fixed identity normalisation on pre-normed states
    q_ref.load_state_dict({k: v for k, v in q.state_dict().items() if not k.startswith("bn_")})
    torch.testing.assert_close(q(s, a), q_ref(x_s, a), rtol=1e-4, atol=1e-4)
    got = q.counterfactual_onehot(s, a)
    torch.testing.assert_close(got, q_ref.counterfactual_onehot(x_s, a), rtol=1e-4, atol=1e-4)


SPEC = AgentSpec.continuous(3, 12, 4, 2, low=-1.0, high=1.0)
SMALL = dict(
    critic_hidden=(16, 16),
    actor_hidden=(16,),
    par_hidden=(16,),
    ensemble_size=4,
    input_norm="batch",
)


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
        up.grad_hook = lambda ps, got=got: (
            got.append([p.grad.clone() for p in ps]) if not got else None
        )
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


def test_actor_input_norm_is_batchnorm_in_training_and_dataset_stats_in_eval():
    from plcql_ray.core.networks import ContinuousActors

    spec = AgentSpec.continuous(3, 15, 5, 2, low=-1.0, high=1.0)
    torch.manual_seed(0)
    actors = ContinuousActors(spec, (8,), batch_norm=True)
    norm = actors.net.obs_norm
    norm.set(torch.full((3, 5), 2.0), torch.full((3, 5), 0.5))
    with torch.no_grad():
        norm.weight.uniform_(0.5, 1.5)
        norm.bias.uniform_(-0.5, 0.5)
    obs = torch.randn(16, 3, 5)
    bn = nn.BatchNorm1d(5).train()
    for i in range(3):  # each agent's inputs over the call's rows
        with torch.no_grad():
            bn.weight.copy_(norm.weight[i])
            bn.bias.copy_(norm.bias[i])
        torch.testing.assert_close(norm(obs)[:, i], bn(obs[:, i]), rtol=1e-5, atol=1e-5)
    norm.eval()
    torch.testing.assert_close(norm(obs), (obs - 2.0) / 0.5 * norm.weight + norm.bias)
    norm.train()  # one row (a rollout in training mode) falls back to the dataset's
    torch.testing.assert_close(norm(obs[:1]), (obs[:1] - 2.0) / 0.5 * norm.weight + norm.bias)


@pytest.mark.parametrize("batch", [True, False])
def test_forward_actions_equals_the_critic_on_every_repeated_state(batch):
    """SPaCQL's target: G joint actions per next state, the state block computed once. It
    must equal the critic on the materialised (state, joint action) rows, whose batch
    statistics repeat each state G times."""
    q = _q(batch)
    G, B = 3, 8
    s, a = torch.randn(B, S) * 2 + 1, torch.rand(G, B, n, A)
    got = q.forward_actions(s, a)  # (E, G, B), one group
    rows = q(s.repeat(G, 1), a.reshape(G * B, n, A)).reshape(E, G, B)
    torch.testing.assert_close(got, rows, rtol=1e-4, atol=1e-4)
    # evaluated a group of joint actions at a time (1 and 2 of the 3 per group): the same
    for budget in (1, 2 * E * B * H[0]):
        torch.testing.assert_close(
            q.forward_actions(s, a, budget=budget), got, rtol=1e-5, atol=1e-5
        )
    if batch:
        want = _bn_reference(q, s.repeat(G, 1), a.reshape(G * B, n, A)).reshape(E, G, B)
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
