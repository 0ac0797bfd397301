"""The reference learners in the same code path: behaviour cloning (``bc``) and
MA-TD3+BC (``ma-td3bc``)."""

from __future__ import annotations

import math

import pytest
import torch

from plcql_ray.core import losses
from plcql_ray.core.batch import Batch, random_batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

SPEC = AgentSpec.continuous(3, 12, 4, 2, low=-2.0, high=1.0)
DSPEC = AgentSpec.discrete_agents(3, 12, 4, 5)
SMALL = dict(critic_hidden=(16, 16), actor_hidden=(32,), par_hidden=(16,))


def _deterministic_policy_batch(spec: AgentSpec, size: int, seed: int) -> Batch:
    """A dataset of one deterministic policy: each agent's action a fixed function of its
    own observation (continuous: inside the bounds; discrete: an argmax over legal ones)."""
    b = random_batch(spec, size, seed=seed)
    if spec.discrete:
        w = torch.randn(
            b.obs.shape[-1], spec.n_actions_max, generator=torch.Generator().manual_seed(11)
        )
        scores = (3.0 * b.obs @ w).masked_fill(~b.legal, -float("inf"))
        act = scores.argmax(-1)
    else:
        low, high, mask = spec.bounds()
        unit = torch.tanh(1.5 * b.obs[..., : spec.act_dim] - 0.3 * b.obs[..., 1:2])
        act = (low + 0.5 * (unit + 1) * (high - low)) * mask
    return Batch(**{**b.__dict__, "actions": act})


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_bc_recovers_a_deterministic_behaviour_policy(spec):
    train = _deterministic_policy_batch(spec, 512, seed=1)
    held_out = _deterministic_policy_batch(spec, 256, seed=2)
    up = PLCQLUpdater(CoreConfig(variant="bc", actor_lr=3e-3, **SMALL), spec, seed=0)
    for _ in range(400):
        r = up.update(train)
    assert math.isnan(r.metrics()["losses/critic_td"]) and r.actor_updated
    with torch.no_grad():
        if spec.discrete:
            pred = up.nets.actor(held_out.obs, held_out.legal).argmax(-1)
            agree = (pred == held_out.actions).float().mean()
            assert agree > 0.9, float(agree)
        else:
            act, _ = up.nets.actor(held_out.obs)  # in the bounds
            err = (
                ((act - held_out.actions).abs() * up.act_mask).sum()
                / up.act_mask.sum()
                / held_out.size
            )
            assert err < 0.05 * 3.0, float(err)  # 5% of the action range (high - low = 3)


def test_bc_trains_only_the_actors():
    b = random_batch(SPEC, 64)
    up = PLCQLUpdater(CoreConfig(variant="bc", **SMALL), SPEC, seed=0)
    critic = [p.clone() for p in up.nets.critic.parameters()]
    par = [p.clone() for p in up.nets.par.parameters()]
    actor = [p.clone() for p in up.nets.actor.parameters()]
    up.update(b)
    assert all(torch.equal(a, p) for a, p in zip(critic, up.nets.critic.parameters()))
    assert all(torch.equal(a, p) for a, p in zip(par, up.nets.par.parameters()))
    assert any(not torch.equal(a, p) for a, p in zip(actor, up.nets.actor.parameters()))
    # the loss is the squared error on the tanh scale, computed by hand before the step
    twin = PLCQLUpdater(CoreConfig(variant="bc", **SMALL), SPEC, seed=0)
    with torch.no_grad():
        _, pre = twin.nets.actor(b.obs)
        low, high, mask = SPEC.bounds()
        data = 2 * (b.actions - low) / (high - low) - 1
        want = (((torch.tanh(pre) - data) ** 2) * mask).sum() / (b.size * mask.sum())
    loss = twin.update(b).metrics()["losses/actor"]
    assert loss == pytest.approx(float(want), rel=1e-5)


def _params(up: PLCQLUpdater) -> list[torch.Tensor]:
    return [p.detach().clone() for p in up.nets.parameters()]


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_ma_td3bc_at_weight_zero_is_plain_ma_td3(spec):
    """MA-TD3: twin Q, every agent's next action from the target actors, no penalty, the
    paper's actor. ma-td3bc with actor_bc 0 must be exactly that: k = n with alpha 0 and
    E = 2, parameter for parameter after several rounds; and its alpha is unused."""
    from plcql_ray.core.methods import TD3BC_SETTINGS

    b = random_batch(spec, 64, seed=3)
    plain = dict(variant="k-n", ensemble_size=2, alpha=0.0, actor_bc=0.0, **SMALL)
    runs = {  # with TD3+BC's settings, and with CFCQL's (ma-td3bc-cfcql)
        "ma-td3bc": CoreConfig(variant="ma-td3bc", actor_bc=0.0, alpha=5.0, **SMALL),
        "ma-td3": CoreConfig(**plain, **dict(TD3BC_SETTINGS)),
        "ma-td3bc-cfcql": CoreConfig(variant="ma-td3bc-cfcql", actor_bc=0.0, alpha=5.0, **SMALL),
        "ma-td3-cfcql": CoreConfig(**plain),
    }
    ups = {k: PLCQLUpdater(c, spec, seed=7) for k, c in runs.items()}
    for _ in range(11):  # two actor rounds (policy_delay 5) and a bit
        res = {k: up.update(b) for k, up in ups.items()}
    for name, same in (("ma-td3bc", "ma-td3"), ("ma-td3bc-cfcql", "ma-td3-cfcql")):
        for a, c in zip(_params(ups[name]), _params(ups[same])):
            torch.testing.assert_close(a, c, rtol=0, atol=0)
        assert res[name].metrics()["losses/penalty"] == 0.0
        assert ups[name].nets.critic.ensemble == 2
    # and the two settings are different learners
    assert any(
        not torch.equal(a, c)
        for a, c in zip(_params(ups["ma-td3bc"]), _params(ups["ma-td3bc-cfcql"]))
    )


def test_ma_td3bc_defaults_to_td3bc_weight_and_differs_from_weight_zero():
    cfg = CoreConfig(variant="ma-td3bc", **SMALL)
    assert cfg.effective_actor_bc == 0.4 and cfg.effective_alpha == 0.0  # TD3+BC's alpha 2.5
    assert CoreConfig(variant="plcql").effective_actor_bc == 0.0  # Algorithm 1's actor
    b = random_batch(SPEC, 64, seed=3)
    a = PLCQLUpdater(cfg, SPEC, seed=7)
    z = PLCQLUpdater(CoreConfig(variant="ma-td3bc", actor_bc=0.0, **SMALL), SPEC, seed=7)
    for _ in range(5):
        ra, rz = a.update(b), z.update(b)
    # the same critic step, a different actor loss: -Q/mean|Q| + 0.4 x BC against -Q
    assert ra.metrics()["losses/critic_td"] == rz.metrics()["losses/critic_td"]
    with torch.no_grad():
        _, pre = a.nets.actor(b.obs)
        data = losses.unit_actions(b.actions, a.low, a.high, a.act_mask)
        clone = losses.bc_loss_continuous(torch.tanh(pre), data, a.act_mask)
    assert float(clone) > 0
    assert ra.metrics()["losses/actor"] != rz.metrics()["losses/actor"]
