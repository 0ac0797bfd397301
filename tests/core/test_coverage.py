"""The coverage-priced bandit reward: its coverage model (random network distillation on
the joint (s, a)), the reward's arithmetic, the PAR warm-up and the updater's handling of
the extra model (optimiser, checkpoint, initialisation of everything else)."""

from __future__ import annotations

import math

import pytest
import torch

from plcql_ray.core import losses
from plcql_ray.core.batch import random_batch
from plcql_ray.core.config import ConfigError, CoreConfig
from plcql_ray.core.networks import CoverageModel
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

SPEC = AgentSpec.continuous(3, 12, 4, 2, low=0.0, high=1.0)
DSPEC = AgentSpec.discrete_agents(3, 12, 4, 5)
SMALL = dict(critic_hidden=(16, 16), actor_hidden=(16,), par_hidden=(16,), ensemble_size=4)
COVERAGE = dict(bandit_reward="coverage-priced", coverage_price=0.5)


def _cfg(**kw):
    return CoreConfig(**{**SMALL, **kw})


def test_coverage_target_is_fixed_buffers_and_only_the_predictor_trains():
    m = CoverageModel(4, 3, 2, (16, 16))
    names = {n for n, _ in m.named_parameters()}
    assert names and all(n.startswith("predictor.") for n in names)
    assert any(n.startswith("target.") for n, _ in m.named_buffers())
    assert any(k.startswith("target.") for k in m.state_dict())  # saved with the model


def test_novelty_grows_away_from_the_data():
    """Fitted on a tight cluster of joint actions (two agents near 0, one spread out, as
    the testbed's sparse state), the error at the corner where every agent deviates is
    many times the data's; at a single agent's deviation it stays near the data's."""
    torch.manual_seed(0)
    m = CoverageModel(2, 3, 1, (64, 64))
    opt = torch.optim.Adam(m.predictor.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    s = torch.zeros(512, 2)
    s[:, 0] = 1.0
    for _ in range(1500):
        a = 0.03 * torch.randn(512, 3, 1, generator=g)
        who = torch.randint(0, 3, (512,), generator=g)
        a[torch.arange(512), who, 0] = 2 * torch.rand(512, generator=g) - 1
        opt.zero_grad()
        m.error(s, a).mean().backward()
        opt.step()
    with torch.no_grad():
        err_data = m.error(s, a)
        single = torch.zeros(1, 3, 1)
        single[0, 0, 0] = 1.0
        corner = torch.ones(1, 3, 1)
        nu_single = losses.relative_novelty(m.error(s[:1], single), err_data)
        nu_corner = losses.relative_novelty(m.error(s[:1], corner), err_data)
    assert float(nu_single) < 3.0
    assert float(nu_corner) > 5.0 * float(nu_single)


def test_coverage_priced_reward_and_relative_novelty_by_hand():
    q_mean = torch.tensor([1.0, 0.5, -0.2])
    nu = losses.relative_novelty(torch.tensor([0.2, 1.0, 4.0]), torch.tensor([0.1, 0.3]))  # /0.2
    assert torch.allclose(nu, torch.tensor([1.0, 5.0, 20.0]))
    r = losses.bandit_reward(
        torch.zeros(3),
        torch.zeros(3),
        1.0,
        form="coverage-priced",
        q_mean=q_mean,
        novelty=nu,
        price=0.1,
    )
    assert torch.allclose(r, torch.tensor([0.9, 0.0, -2.2]))
    with pytest.raises(ValueError, match="coverage-priced: needs"):
        losses.bandit_reward(torch.zeros(3), torch.zeros(3), 1.0, form="coverage-priced")


@pytest.mark.parametrize(
    "kw,msg",
    [
        (
            dict(
                coverage_price=-0.1, **{k: v for k, v in COVERAGE.items() if k != "coverage_price"}
            ),
            "coverage_price: must be >= 0",
        ),
        (dict(par_warmup=-1), "par_warmup: must be >= 0"),
        (dict(bandit_reward="coverage"), "bandit_reward: expected one of"),
    ],
)
def test_config_errors(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        CoreConfig(**kw).validate(3)


def test_par_warmup_resolves_per_reward_form():
    assert CoreConfig().par_warmup_updates == 0
    assert CoreConfig(**COVERAGE).par_warmup_updates == 750
    assert CoreConfig(**COVERAGE, par_warmup=7).par_warmup_updates == 7
    assert CoreConfig(par_warmup=3).par_warmup_updates == 3


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_updater_trains_the_coverage_model_and_holds_pi_par_during_warmup(spec):
    up = PLCQLUpdater(_cfg(**COVERAGE, par_warmup=3), spec, seed=2)
    assert up.coverage_opt is not None
    b = random_batch(spec, 64)
    par0 = [p.detach().clone() for p in up.nets.par.parameters()]
    target0 = {k: v.clone() for k, v in up.nets.coverage.target.state_dict().items()}
    pred0 = [p.detach().clone() for p in up.nets.coverage.predictor.parameters()]
    for _ in range(3):
        m = up.update(b).metrics()
        assert math.isfinite(m["par/novelty"]) and m["par/novelty"] > 0
        assert math.isnan(m["par/policy_loss"])  # no PPO step yet
    assert all(torch.equal(a, p) for a, p in zip(par0, up.nets.par.parameters()))
    m = up.update(b).metrics()
    assert math.isfinite(m["par/policy_loss"])
    assert not all(torch.equal(a, p) for a, p in zip(par0, up.nets.par.parameters()))
    assert all(torch.equal(v, up.nets.coverage.target.state_dict()[k]) for k, v in target0.items())
    pred = up.nets.coverage.predictor.parameters()
    assert not all(torch.equal(a, p) for a, p in zip(pred0, pred))


def test_other_networks_start_as_without_the_coverage_model():
    a = PLCQLUpdater(_cfg(), SPEC, seed=4)
    c = PLCQLUpdater(_cfg(**COVERAGE), SPEC, seed=4)
    sa = a.nets.state_dict()
    sc = {k: v for k, v in c.nets.state_dict().items() if not k.startswith("coverage.")}
    assert sa.keys() == sc.keys() and all(torch.equal(sa[k], sc[k]) for k in sa)
    assert a.nets.coverage is None
    assert "par/novelty" not in a.update(random_batch(SPEC, 32)).metrics()


def test_checkpoint_resume_with_the_coverage_model_gives_identical_next_update():
    b = random_batch(SPEC, 64)
    a = PLCQLUpdater(_cfg(**COVERAGE, par_warmup=1), SPEC, seed=11)
    for _ in range(3):
        a.update(b)
    state = a.state_dict()
    assert "coverage_opt" in state
    expected = a.update(b).metrics()
    c = PLCQLUpdater(_cfg(**COVERAGE, par_warmup=1), SPEC, seed=999)
    c.load_state_dict(state)
    got = c.update(b).metrics()

    def nan_safe(d):
        return {k: ("nan" if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}

    assert nan_safe(got) == nan_safe(expected)
