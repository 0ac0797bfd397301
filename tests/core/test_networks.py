"""Vectorised networks against straightforward references."""

from __future__ import annotations

import pytest
import torch

from plcql_ray.core.networks import ContinuousActors, DiscreteActors, QEnsemble
from plcql_ray.core.spec import AgentSpec
from tests.core.oracles import (
    concatenated_counterfactual,
    concatenated_forward,
)


def _q(E=4, S=7, n=3, A=2, H=(16, 8)):
    torch.manual_seed(0)
    return QEnsemble(E, S, n, A, H)


def test_forward_equals_concatenated_reference():
    q = _q()
    s, a = torch.randn(11, 7), torch.randn(11, 3, 2)
    torch.testing.assert_close(q(s, a), concatenated_forward(q, s, a), rtol=1e-5, atol=1e-5)


def test_members_are_independent_networks():
    q = _q()
    s, a = torch.randn(5, 7), torch.randn(5, 3, 2)
    full = q(s, a)
    for j in range(q.ensemble):
        torch.testing.assert_close(q(s, a, members=slice(j, j + 1))[0], full[j])
    assert not torch.allclose(full[0], full[1])  # independent initialisation


def test_counterfactual_equals_materialised_joint_inputs():
    q = _q()
    B, n, X, A = 6, 3, 4, 2
    s, a = torch.randn(B, 7), torch.randn(B, n, A)
    cand = torch.randn(n, B, X, A)
    got = q.counterfactual(s, a, cand)  # (E, n, B, X)
    # explicit loop reference: agent i's action replaced by cand[i, b, x]
    for i in range(n):
        for x in range(X):
            joint = a.clone()
            joint[:, i] = cand[i, :, x]
            torch.testing.assert_close(
                got[:, i, :, x], concatenated_forward(q, s, joint), rtol=1e-5, atol=1e-5
            )
    torch.testing.assert_close(
        got, concatenated_counterfactual(q, s, a, cand), rtol=1e-5, atol=1e-5
    )


def test_counterfactual_onehot_enumerates_every_action():
    E, S, n, K = 3, 5, 2, 4
    q = _q(E, S, n, K)
    B = 5
    s = torch.randn(B, S)
    acts = torch.randint(0, K, (B, n))
    a = torch.nn.functional.one_hot(acts, K).float()
    got = q.counterfactual_onehot(s, a)  # (E, n, B, K)
    eye = torch.eye(K)
    cand = eye[None, None].expand(n, B, K, K)
    torch.testing.assert_close(
        got, concatenated_counterfactual(q, s, a, cand), rtol=1e-5, atol=1e-5
    )


def test_gradients_of_split_layer_match_reference():
    q = _q()
    s, a, cand = torch.randn(4, 7), torch.randn(4, 3, 2), torch.randn(3, 4, 5, 2)
    q.counterfactual(s, a, cand).logsumexp(-1).sum().backward()
    g_fast = [p.grad.clone() for p in q.parameters()]
    q.zero_grad()
    concatenated_counterfactual(q, s, a, cand).logsumexp(-1).sum().backward()
    for gf, p in zip(g_fast, q.parameters()):
        torch.testing.assert_close(gf, p.grad, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("A", [2, 5, 9])  # 9: above FUSED_MAX_ACTION, the matmul path
@pytest.mark.parametrize("batch_norm", [False, True])
def test_fused_formulation_equals_the_matmul_one(A, batch_norm):
    """``fused=True`` (what the compiled penalty runs) computes the same Q and gradients:
    elementwise first-layer action term and a product-sum output unit."""
    torch.manual_seed(1)
    q = QEnsemble(4, 7, 3, A, (16, 8), batch_norm=batch_norm)
    s, a, cand = torch.randn(6, 7), torch.randn(6, 3, A), torch.randn(3, 6, 5, A)
    grads, outs = [], []
    for fused in (False, True):
        q.zero_grad()
        out = q.counterfactual(s, a, cand, fused=fused)
        out.logsumexp(-1).sum().backward()
        outs.append(out.detach())
        grads.append([p.grad.clone() for p in q.parameters()])
        rows = q.counterfactual_rows(s.expand(3, 6, 7), a.expand(3, 6, 3, A), cand, fused=fused)
        outs.append(rows.detach())
    torch.testing.assert_close(outs[2], outs[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(outs[3], outs[1], rtol=1e-5, atol=1e-5)
    for g0, g1 in zip(*grads):
        torch.testing.assert_close(g1, g0, rtol=1e-4, atol=1e-5)


def test_continuous_actors_respect_heterogeneous_bounds():
    spec = AgentSpec(
        2,
        9,
        5,
        False,
        3,
        ((0.0, 0.0, 0.0), (-2.0, -2.0, 0.0)),
        ((1.0, 1.0, 1.0), (2.0, 2.0, 0.0)),
        (3, 2),
    )
    for shared in (False, True):
        actor = ContinuousActors(spec, (16,), shared)
        with torch.no_grad():
            for layer in actor.net.layers:
                layer.weight.mul_(50)  # saturate tanh
        act, pre = actor(torch.randn(200, 2, 5))
        assert act.shape == (200, 2, 3)
        assert (act[:, 0] >= 0).all() and (act[:, 0] <= 1).all()
        assert (act[:, 1, :2] >= -2).all() and (act[:, 1, :2] <= 2).all()
        assert (act[:, 1, 2] == 0).all() and (pre[:, 1, 2] == 0).all()


def test_shared_actor_uses_agent_id():
    spec = AgentSpec.continuous(3, 12, 4, 2)
    actor = ContinuousActors(spec, (16,), shared=True)
    obs = torch.randn(1, 1, 4).expand(1, 3, 4)  # identical observations
    act, _ = actor(obs)
    assert not torch.allclose(act[0, 0], act[0, 1])  # the id input tells agents apart
    assert sum(p.numel() for p in actor.parameters()) < sum(
        p.numel() for p in ContinuousActors(spec, (16,), shared=False).parameters()
    )


def test_discrete_actors_never_pick_illegal_or_padding_actions():
    spec = AgentSpec(2, 6, 3, True, num_actions=(2, 4))
    actor = DiscreteActors(spec, (8,))
    legal = torch.ones(500, 2, 4, dtype=torch.bool)
    legal[:, 1, 1] = False
    logits = actor(torch.randn(500, 2, 3), legal)
    assert torch.isinf(logits[:, 0, 2:]).all()  # agent 0 has only 2 actions
    assert torch.isinf(logits[:, 1, 1]).all()
    from plcql_ray.core.par import sample_categorical

    x = sample_categorical(logits, torch.Generator().manual_seed(0))
    assert (x[:, 0] < 2).all() and (x[:, 1] != 1).all()
