"""The baselines with losses of their own (``core.baselines``) and the per-variant settings
(ma-td3bc's published TD3+BC ones): each loss against a hand computation, learning on a
one-step problem whose answer is known, and an exact resume."""

from __future__ import annotations

import math

import pytest
import torch

from plcql_ray.core import baselines, losses
from plcql_ray.core.batch import Batch, encode_actions, random_batch
from plcql_ray.core.config import ConfigError, CoreConfig, field_listing
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

SPEC = AgentSpec.continuous(3, 12, 4, 2, low=-2.0, high=1.0)
DSPEC = AgentSpec.discrete_agents(3, 12, 4, 5)
SMALL = dict(critic_hidden=(16, 16), actor_hidden=(32,), par_hidden=(16,))


# ---- per-variant settings ------------------------------------------------------------------
def test_ma_td3bc_takes_td3bc_published_settings_unless_given():
    c = CoreConfig(variant="ma-td3bc")
    assert (c.target_noise, c.target_noise_clip, c.policy_delay, c.tau) == (0.2, 0.5, 2, 0.005)
    assert (c.critic_lr, c.actor_lr, c.actor_reg, c.max_grad_norm) == (3e-4, 3e-4, 0.0, None)
    assert c.effective_actor_bc == 0.4  # alpha 2.5
    # CFCQL's settings: the old MA-TD3+BC, and every method without settings of its own
    for v in ("ma-td3bc-cfcql", "cfcql", "plcql"):
        d = CoreConfig(variant=v)
        assert (d.target_noise, d.target_noise_clip, d.policy_delay, d.tau) == (0.05, 0.1, 5, 0.01)
        assert (d.actor_reg, d.max_grad_norm) == (1e-3, 0.5)
    # a value given explicitly wins, also one equal to the declared default
    e = CoreConfig(variant="ma-td3bc", tau=0.01, policy_delay=5, max_grad_norm=0.5)
    assert (e.tau, e.policy_delay, e.max_grad_norm, e.target_noise) == (0.01, 5, 0.5, 0.2)
    # the resolved values are plain numbers; a config rebuilt from them is the same
    assert type(c.tau) is float and type(CoreConfig().policy_delay) is int
    assert CoreConfig.from_dict(c.to_dict()) == c
    # the field table says which methods set a field themselves
    table = field_listing()
    (tau,) = [ln for ln in table.splitlines() if ln.startswith("| `tau` |")]
    assert "the methods' own: " in tau and "ma-td3bc 0.005" in tau and "plcql" not in tau


def test_ma_td3bc_settings_reach_the_learner_through_plcqlconfig():
    from plcql_ray.algorithm.plcql import PLCQLConfig

    core = PLCQLConfig().training(variant="ma-td3bc").core_config()
    assert (core.tau, core.policy_delay, core.max_grad_norm) == (0.005, 2, None)
    core = PLCQLConfig().training(variant="ma-td3bc", tau=0.02).core_config()
    assert core.tau == 0.02 and core.policy_delay == 2
    assert PLCQLConfig().training(variant="cfcql").core_config().tau == 0.01


@pytest.mark.parametrize(
    "kw,discrete,msg",
    [
        (dict(variant="omar"), True, "'omar' is defined for continuous actions only"),
        (dict(variant="awac"), False, "'awac' is defined for discrete actions only"),
        (dict(variant="maicq"), False, "'maicq' is defined for discrete actions only"),
        (dict(maicq_actor_beta=0.0), True, "maicq_actor_beta: must be > 0"),
        (dict(maicq_hidden=()), True, "maicq_hidden: expected widths"),
        (dict(variant="macql", penalty_form="expectation"), False, "macql's penalty"),
        (dict(omar_coe=1.5), False, "omar_coe: must be within"),
        (dict(omar_samples=0), False, "omar_samples: must be >= 1"),
        (dict(awr_beta=0.0), True, "awr_beta: must be > 0"),
    ],
)
def test_baseline_validation_errors(kw, discrete, msg):
    with pytest.raises(ConfigError, match=msg):
        CoreConfig(**kw).validate(3, discrete)


# ---- MACQL -----------------------------------------------------------------------------------
def _hand_joint_penalty(up, b, a, joint, logd, alpha, temp):
    """alpha sum_j mean_b (T log sum_m exp((Q_j(s_b, joint_bm) - logd_bm) / T) - Q_j(s_b, a_b)),
    one critic call per (transition, sample)."""
    E = up.cfg.ensemble
    total = 0.0
    with torch.no_grad():
        for t in range(b.size):
            q_data = up.nets.critic(b.state[t : t + 1], a[t : t + 1])[:, 0]  # (E,)
            qs = torch.stack(
                [
                    up.nets.critic(b.state[t : t + 1], joint[t, m][None])[:, 0]
                    for m in range(joint.shape[1])
                ],
                dim=1,
            )  # (E, M)
            for j in range(E):
                x = (qs[j] - logd[t]) / temp
                lse = temp * math.log(float(torch.exp(x.double()).sum()))
                total += (lse - float(q_data[j])) / b.size
    return alpha * total


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_macql_penalty_is_the_joint_logsumexp_by_hand(spec):
    cfg = CoreConfig(variant="macql", alpha=0.7, lse_temperature=2.0, cql_samples=4, **SMALL)
    up = PLCQLUpdater(cfg, spec, seed=3)
    b = random_batch(spec, 6, seed=5)
    a = encode_actions(b.actions, spec)
    y = torch.randn(b.size, generator=torch.Generator().manual_seed(0))
    state = up.gen.get_state()
    got = cfg.method.critic_loss(up, b, a, y)
    up.gen.set_state(state)
    joint, logd = baselines.joint_samples(up, b)
    assert joint.shape == (6, 4, 3, a.shape[-1])
    if spec.discrete:  # each agent's sample is one of its legal actions, one-hot
        idx = joint.argmax(-1)
        legal = b.legal[:, None].expand(*idx.shape, b.legal.shape[-1])  # (B, M, n, K)
        assert torch.all(legal.gather(-1, idx[..., None]))
        assert torch.all(joint.sum(-1) == 1)
        assert torch.allclose(logd[:, 0], -b.legal.sum(-1).float().log().sum(-1))
    else:  # every agent's action is a sample (not the data's), inside the box
        low, high, mask = spec.bounds()
        assert torch.all((joint >= low - 1e-6) & (joint <= high + 1e-6))
        assert not torch.isclose(joint, a[:, None]).all(-1).any()
        width = ((high - low) * mask + (1 - mask)).log().sum()
        assert torch.allclose(logd, torch.full_like(logd, -float(width)))
    want = _hand_joint_penalty(up, b, a, joint, logd, 0.7, 2.0)
    assert float(got.penalty) == pytest.approx(want, rel=1e-4, abs=1e-5)
    q = up.nets.critic(b.state, a).detach()
    assert float(got.td) == pytest.approx(float(((q - y) ** 2).mean(1).sum()), rel=1e-5)
    assert all(p.grad is not None for p in up.nets.critic.parameters())


def test_macql_with_one_agent_is_cfcql():
    """With one agent the joint action is that agent's action: the joint penalty and the
    counterfactual one are the same number, from the same samples."""
    spec = AgentSpec.continuous(1, 6, 4, 2, low=-1.0, high=1.0)
    b = random_batch(spec, 16, seed=2)
    a = encode_actions(b.actions, spec)
    y = torch.zeros(b.size)
    out = {}
    for v in ("macql", "cfcql"):
        up = PLCQLUpdater(CoreConfig(variant=v, implementation="plain", **SMALL), spec, seed=4)
        out[v] = up.cfg.method.critic_loss(up, b, a, y)
    assert float(out["macql"].penalty) == pytest.approx(float(out["cfcql"].penalty), rel=1e-5)


def test_macql_penalty_differs_from_the_counterfactual_with_several_agents():
    b = random_batch(SPEC, 32, seed=2)
    a = encode_actions(b.actions, SPEC)
    out = {}
    for v in ("macql", "cfcql"):
        up = PLCQLUpdater(CoreConfig(variant=v, implementation="plain", **SMALL), SPEC, seed=4)
        out[v] = float(up.cfg.method.critic_loss(up, b, a, torch.zeros(b.size)).penalty)
    assert abs(out["macql"] - out["cfcql"]) > 1e-3


# ---- OMAR ------------------------------------------------------------------------------------
def test_omar_search_finds_the_best_action_of_a_known_q():
    """Q_1(a_i) = -|a_i - c_i|^2: the search ends near c_i from the first round's wide
    Gaussian, and keeps the policy's action where it is already the best."""
    n, B, A = 3, 8, 2
    c = torch.tensor([[0.5, -0.3], [-0.7, 0.2], [0.1, 0.9]])  # (n, A)
    mask = torch.ones(n, A)

    def q_fn(cand):  # (n, B, X, A) -> (n, B, X)
        return -((cand - c[:, None, None]) ** 2).sum(-1)

    cfg = CoreConfig(omar_iters=6, omar_samples=64)
    far = torch.full((B, n, A), -1.0)
    best = baselines.omar_search(q_fn, far, mask, cfg, torch.Generator().manual_seed(0))
    assert (best - c[None]).abs().max() < 0.15
    at_c = c[None].expand(B, n, A).clone()
    kept = baselines.omar_search(q_fn, at_c, mask, cfg, torch.Generator().manual_seed(0))
    assert torch.equal(kept, at_c)


def test_omar_actor_loss_by_hand_and_at_coe_zero_is_algorithm_1s():
    q_pi = torch.tensor([[1.0, 2.0], [3.0, -1.0]])  # (n, B)
    tanh_pi = torch.tensor([[[0.5, 0.0]], [[-0.5, 0.0]]]).expand(2, 2, 2).clone()  # (B,n,A)
    tanh_pi[:, 1] = torch.tensor([0.2, 0.4])
    target = torch.zeros(2, 2, 2)
    mask = torch.tensor([[1.0, 0.0], [1.0, 1.0]])  # agent 0 has one action dim
    got = baselines.omar_actor_loss(q_pi, tanh_pi, target, mask, coe=0.7, reg=0.01)
    mimic0 = (0.5**2 + 0.5**2) / 2  # agent 0: one dim, two rows
    mimic1 = (0.2**2 + 0.4**2) * 2 / 4  # agent 1: two dims, two rows
    want = 0.7 * (mimic0 + mimic1) / 2 - 0.3 * 1.25 + 0.01 * (mimic0 + mimic1)
    assert float(got) == pytest.approx(want, rel=1e-6)
    # coe 0: -mean Q + the regulariser, Algorithm 1's actor loss (actor_loss_continuous)
    pre = torch.atanh(tanh_pi.clamp(-0.999, 0.999))
    zero = baselines.omar_actor_loss(q_pi, torch.tanh(pre), target, mask, 0.0, 0.01)
    ref = losses.actor_loss_continuous(q_pi, pre * mask, mask, 0.01, "tanh")
    assert float(zero) == pytest.approx(float(ref), rel=1e-6)


def test_omar_trains_actors_and_critic_and_uses_its_settings():
    cfg = CoreConfig(variant="omar", **SMALL)
    assert cfg.policy_delay == 1 and cfg.target_noise == 0.0 and cfg.effective_alpha == 1.0
    up = PLCQLUpdater(cfg, SPEC, seed=0)
    b = random_batch(SPEC, 64, seed=1)
    before = [p.clone() for p in up.nets.actor.parameters()]
    r = up.update(b)
    assert r.actor_updated and r.metrics()["losses/penalty"] != 0.0
    assert any(not torch.equal(x, p) for x, p in zip(before, up.nets.actor.parameters()))


# ---- AWAC ------------------------------------------------------------------------------------
def test_awac_actor_loss_by_hand():
    logits = torch.tensor([[[0.0, 1.0, -float("inf")], [2.0, 0.0, 0.0]]])  # (B=1, n=2, K=3)
    q_all = torch.tensor([[[1.0, 3.0, 100.0]], [[0.5, -1.0, 2.0]]])  # (n, B, K)
    actions = torch.tensor([[0, 2]])
    got = baselines.awac_actor_loss(logits, q_all, actions, beta=0.5)
    p0 = torch.softmax(torch.tensor([0.0, 1.0]), 0)
    p1 = torch.softmax(torch.tensor([2.0, 0.0, 0.0]), 0)
    v0 = float(p0 @ torch.tensor([1.0, 3.0]))  # the illegal action's Q does not count
    v1 = float(p1 @ torch.tensor([0.5, -1.0, 2.0]))
    w0, w1 = math.exp(0.5 * (1.0 - v0)), math.exp(0.5 * (2.0 - v1))
    want = -(w0 * math.log(p0[0]) + w1 * math.log(p1[2])) / 2
    assert float(got) == pytest.approx(want, rel=1e-6)
    # the weight is capped at 100
    capped = baselines.awac_actor_loss(logits, q_all * 100, actions, beta=1.0)
    assert float(capped) <= -100 * (math.log(p0[0]) + math.log(p1[2])) / 2 + 1e-4


def test_expected_sarsa_target_by_hand_and_awacs_target():
    logits = torch.tensor([[[0.0, 1.0, -float("inf")], [2.0, 0.0, 0.0]]])  # (B=1, n=2, K=3)
    q_cf = torch.tensor([[[1.0, 3.0, 100.0]], [[0.5, -1.0, 2.0]]])  # (n, B, K)
    got = baselines.expected_sarsa_target(
        torch.tensor([1.0]), torch.tensor([0.0]), q_cf, logits, 0.9
    )
    p0 = torch.softmax(torch.tensor([0.0, 1.0]), 0)
    p1 = torch.softmax(torch.tensor([2.0, 0.0, 0.0]), 0)
    v = (float(p0 @ torch.tensor([1.0, 3.0])) + float(p1 @ torch.tensor([0.5, -1.0, 2.0]))) / 2
    assert float(got[0]) == pytest.approx(1.0 + 0.9 * v, rel=1e-6)
    done = baselines.expected_sarsa_target(
        torch.tensor([1.0]), torch.tensor([1.0]), q_cf, logits, 0.9
    )
    assert float(done[0]) == 1.0
    # the method's target: the online actors at o', the twin target's minimum with each
    # agent's next action varied and the others' the data's
    cfg = CoreConfig(variant="awac", **SMALL)
    assert (cfg.policy_delay, cfg.tau, cfg.critic_lr, cfg.max_grad_norm) == (1, 0.005, 1e-3, 10.0)
    up = PLCQLUpdater(cfg, DSPEC, seed=0)
    b = random_batch(DSPEC, 16, seed=3)
    b = Batch(**{**b.__dict__, "has_next": torch.ones(16, dtype=torch.bool)})
    t = cfg.method.target(up, b)
    with torch.no_grad():
        for r in range(3):  # one transition at a time
            want = 0.0
            for i in range(DSPEC.n_agents):
                pi = torch.softmax(
                    up.nets.actor(b.next_obs[r : r + 1], b.next_legal[r : r + 1])[0, i], 0
                )
                for c in range(DSPEC.n_actions_max):
                    if pi[c] == 0:
                        continue
                    a_c = b.next_actions[r : r + 1].clone()
                    a_c[0, i] = c
                    q = up.nets.critic_target(b.next_state[r : r + 1], encode_actions(a_c, DSPEC))
                    want += float(pi[c]) * float(q.min(0).values[0]) / DSPEC.n_agents
            y = float(b.reward[r] * up.reward_scale + cfg.gamma * (1 - b.terminated[r]) * want)
            assert float(t.y[r]) == pytest.approx(y, rel=1e-5, abs=1e-6)


# ---- IQL -------------------------------------------------------------------------------------
def test_expectile_loss_by_hand_and_its_minimiser():
    diff = torch.tensor([1.0, -2.0, 0.5])
    got = baselines.expectile_loss(diff, 0.7)
    assert float(got) == pytest.approx((0.7 * 1.0 + 0.3 * 4.0 + 0.7 * 0.25) / 3)
    # the v minimising mean expectile_loss(x - v) is x's 0.9-expectile: above the mean
    x = torch.randn(2000, generator=torch.Generator().manual_seed(0))
    v = torch.zeros((), requires_grad=True)
    opt = torch.optim.Adam([v], lr=0.05)
    for _ in range(600):
        opt.zero_grad()
        baselines.expectile_loss(x - v, 0.9).backward()
        opt.step()
    w = torch.where(x < v, 0.1, 0.9)  # first-order condition: sum w (x - v) = 0
    v = v.detach()
    assert float((w * (x - v)).sum().abs()) < 1.0 and float(v) > float(x.mean()) + 0.5


@pytest.mark.parametrize("spec", [SPEC, DSPEC], ids=["continuous", "discrete"])
def test_iql_target_is_the_value_of_the_next_state_and_v_steps_by_the_expectile(spec):
    cfg = CoreConfig(variant="iql", **SMALL)
    assert cfg.policy_delay == 1 and cfg.tau == 0.005 and cfg.effective_alpha == 0.0
    up = PLCQLUpdater(cfg, spec, seed=0)
    b = random_batch(spec, 32, seed=1)
    a = encode_actions(b.actions, spec)
    t = cfg.method.target(up, b)
    with torch.no_grad():
        want = b.reward * up.reward_scale + cfg.gamma * (1 - b.terminated) * up.nets.par.v(
            b.next_state
        )
        q_t = up.nets.critic_target(b.state, a).min(0).values
        v_loss = baselines.expectile_loss(q_t - up.nets.par.v(b.state), 0.7)
    torch.testing.assert_close(t.y, want)
    v_before = [p.clone() for p in up.nets.par.value.parameters()]
    pol_before = [p.clone() for p in up.nets.par.policy.parameters()]
    got = cfg.method.critic_loss(up, b, a, t.y)
    assert float(got.penalty) == pytest.approx(float(v_loss), rel=1e-6)  # reported V loss
    assert any(not torch.equal(x, p) for x, p in zip(v_before, up.nets.par.value.parameters()))
    assert all(torch.equal(x, p) for x, p in zip(pol_before, up.nets.par.policy.parameters()))


# ---- MAICQ -----------------------------------------------------------------------------------
def test_qmixer_by_hand_monotone_and_its_coefficients():
    from plcql_ray.core.mixing import QMixer

    torch.manual_seed(0)
    mix = QMixer(state_dim=3, n_agents=2, embed=4)
    s, q = torch.randn(5, 3), torch.randn(5, 2)
    with torch.no_grad():
        for t in range(5):  # one state at a time, the formula written out
            w1 = mix.hyper_w1(s[t]).abs().view(2, 4)
            w2 = mix.hyper_w2(s[t]).abs()
            h = torch.nn.functional.elu(q[t] @ w1 + mix.hyper_b1(s[t]))
            want = h @ w2 + mix.value(s[t : t + 1])[0, 0]
            assert float(mix(q[t : t + 1], s[t : t + 1])[0]) == pytest.approx(float(want), abs=1e-5)
            k = w1 @ w2
            torch.testing.assert_close(mix.k(s[t : t + 1])[0], k / k.sum())
        # monotone: raising any agent's utility never lowers Q_tot
        for i in range(2):
            up = q.clone()
            up[:, i] += 0.5
            assert torch.all(mix(up, s) >= mix(q, s))
        k = mix.k(s)
        assert torch.all(k >= 0) and torch.allclose(k.sum(-1), torch.ones(5))


def test_implicit_weights_and_maicq_target_by_hand():
    q = torch.tensor([1.0, 2.0, -1.0])
    w = baselines.implicit_weights(q, beta=2.0)
    e = [math.exp(x / 2.0) for x in (1.0, 2.0, -1.0)]
    assert [float(x) for x in w] == pytest.approx([3 * x / sum(e) for x in e])
    assert float(w.mean()) == pytest.approx(1.0)
    # beta -> infinity: every weight 1, the SARSA target on the data's next action
    y = baselines.maicq_target(torch.ones(3), torch.tensor([0.0, 1.0, 0.0]), q, 0.9, 1e9)
    assert [float(x) for x in y] == pytest.approx([1 + 0.9 * 1.0, 1.0, 1 + 0.9 * -1.0])
    y = baselines.maicq_target(torch.zeros(3), torch.zeros(3), q, 0.5, 2.0)
    assert [float(x) for x in y] == pytest.approx(
        [0.5 * float(w[i]) * float(q[i]) for i in range(3)]
    )


def test_maicq_actor_loss_by_hand():
    logits = torch.tensor(
        [[[0.0, 1.0, -float("inf")], [2.0, 0.0, 0.0]], [[1.0, 0.0, 0.5], [0.0, 0.0, 0.0]]]
    )  # (B=2, n=2, K=3), agent 0 cannot take action 2 in row 0
    q = torch.tensor([[[1.0, 3.0, 100.0], [0.5, -1.0, 2.0]], [[0.0, 1.0, 2.0], [1.0, 1.0, 4.0]]])
    actions = torch.tensor([[0, 2], [1, 0]])
    coe = torch.tensor([[0.25, 0.75], [0.5, 0.5]])
    beta = 0.7
    got = baselines.maicq_actor_loss(logits, q, actions, coe, beta)
    logp = torch.log_softmax(logits, -1)
    adv = torch.zeros(2, 2)
    for b in range(2):
        for i in range(2):
            legal = torch.isfinite(logits[b, i])
            p = torch.softmax(logits[b, i][legal], 0)
            adv[b, i] = q[b, i, actions[b, i]] - p @ q[b, i][legal]
    want = 0.0
    for i in range(2):  # the softmax over the batch, per agent
        e = torch.exp(adv[:, i] / beta)
        w = 2 * e / e.sum()
        for b in range(2):
            want -= float(coe[b, i] * w[b] * logp[b, i, actions[b, i]])
    assert float(got) == pytest.approx(want / 4, rel=1e-6)


def test_maicq_step_trains_its_own_critic_and_copies_its_target_on_schedule():
    cfg = CoreConfig(variant="maicq", maicq_hidden=(16, 16), maicq_target_every=3, **SMALL)
    assert (cfg.policy_delay, cfg.critic_lr, cfg.actor_lr, cfg.max_grad_norm) == (
        1,
        1e-4,
        5e-4,
        10.0,
    )
    up = PLCQLUpdater(cfg, DSPEC, seed=0)
    mc = up.nets.method_nets
    b = random_batch(DSPEC, 32, seed=1)
    b = Batch(**{**b.__dict__, "has_next": torch.arange(32) % 4 != 0})
    # the target: the data's next joint action where one was logged, by hand
    t = cfg.method.target(up, b)
    with torch.no_grad():
        q_next = mc.q_tot(b.next_state, b.next_obs, t.a_next.argmax(-1), target=True)
        want = baselines.maicq_target(b.reward, b.terminated, q_next, cfg.gamma, 1000.0)
    torch.testing.assert_close(t.y, want)
    logged = b.has_next
    assert torch.equal(t.a_next.argmax(-1)[logged], b.next_actions[logged])
    critic_before = [p.clone() for p in up.nets.critic.parameters()]
    target_before = [p.clone() for p in mc.target.parameters()]
    online_before = [p.clone() for p in mc.online.parameters()]
    res = up.update(b)
    assert float(res.critic.grad_norm) > 0 and float(res.critic.td) > 0
    assert all(torch.equal(x, p) for x, p in zip(critic_before, up.nets.critic.parameters()))
    assert any(not torch.equal(x, p) for x, p in zip(online_before, mc.online.parameters()))
    up.update(b)
    assert all(torch.equal(x, p) for x, p in zip(target_before, mc.target.parameters()))
    up.update(b)  # the third critic step ends with the hard copy
    assert all(torch.equal(x, p) for x, p in zip(mc.target.parameters(), mc.online.parameters()))
    # input statistics reach its networks
    up.nets.set_input_stats(
        dict(
            state_mean=torch.ones(12),
            state_std=torch.full((12,), 2.0),
            obs_mean=torch.zeros(3, 4),
            obs_std=torch.ones(3, 4),
        )
    )
    assert torch.equal(mc.state_norm.mean, torch.ones(12))


# ---- learning: a one-step problem whose best joint action is known --------------------------
LSPEC = AgentSpec.continuous(2, 8, 4, 2, low=-1.0, high=1.0)
LDSPEC = AgentSpec.discrete_agents(2, 8, 4, 5)


def _one_step(spec: AgentSpec, size: int, seed: int, near_best: bool = False):
    """Every transition terminal, reward highest at one action per agent: 0.5 on every
    dim (continuous, -sum_i |a_i - 0.5|^2) or action 1 (discrete, the number of agents
    that took it). Actions uniform (every action legal), or (``near_best``) Gaussian
    about the best. Returns the batch and the best actions."""
    g = torch.Generator().manual_seed(seed)
    b = random_batch(spec, size, seed=seed)
    n = spec.n_agents
    if spec.discrete:
        legal = torch.ones_like(b.legal)
        act = torch.randint(0, spec.n_actions_max, (size, n), generator=g)
        reward = (act == 1).float().sum(-1)
        fields = dict(actions=act, legal=legal, next_legal=legal, reward=reward)
        return Batch(**{**b.__dict__, **fields, "terminated": torch.ones(size)}), 1
    best = torch.full((n, spec.act_dim), 0.5)
    if near_best:
        act = (best + 0.3 * torch.randn((size, n, spec.act_dim), generator=g)).clamp(-1, 1)
    else:
        act = torch.rand((size, n, spec.act_dim), generator=g) * 2 - 1
    reward = -((act - best) ** 2).sum((1, 2))
    fields = dict(actions=act, reward=reward, terminated=torch.ones(size))
    return Batch(**{**b.__dict__, **fields}), best


@pytest.mark.parametrize(
    "variant,spec",
    [
        ("macql", LSPEC),
        ("macql", LDSPEC),
        ("omar", LSPEC),
        ("awac", LDSPEC),
        ("iql", LSPEC),
        ("iql", LDSPEC),
        ("ma-td3bc", LSPEC),
        ("maicq", LDSPEC),
    ],
    ids=["macql-cont", "macql-disc", "omar", "awac", "iql-cont", "iql-disc", "ma-td3bc", "maicq"],
)
def test_baseline_learns_the_best_action_of_a_one_step_problem(variant, spec):
    """Continuous, uniform data: the actors end nearer the best action than the data's
    centre is (0.71 away); ma-td3bc, whose published settings have no regulariser
    against the bounds, on data about the best action, ends within 0.2 of it. Discrete:
    every agent's most likely action is the best one, at more than twice uniform's 0.2."""
    b, best = _one_step(spec, 256, seed=1, near_best=variant == "ma-td3bc")
    kw = dict(critic_hidden=(64, 64), actor_hidden=(32,), par_hidden=(16,), alpha=0.1)
    kw.update(critic_lr=3e-3, actor_lr=3e-3, reward_scale=1.0)
    up = PLCQLUpdater(CoreConfig(variant=variant, **kw), spec, seed=0)
    for _ in range(300):
        up.update(b)
    with torch.no_grad():
        if spec.discrete:
            p = torch.softmax(up.nets.actor(b.obs, b.legal), -1).mean(0)  # (n, K)
            assert torch.all(p.argmax(-1) == best) and float(p[:, best].min()) > 0.4, p
        else:
            act, _ = up.nets.actor(b.obs)
            err = float(((act - best) ** 2).sum(-1).sqrt().mean())
            assert err < (0.2 if variant == "ma-td3bc" else 0.5), err


@pytest.mark.parametrize(
    "variant,spec",
    [
        ("macql", SPEC),
        ("omar", SPEC),
        ("awac", DSPEC),
        ("iql", SPEC),
        ("ma-td3bc", SPEC),
        ("maicq", DSPEC),
    ],
    ids=["macql", "omar", "awac", "iql", "ma-td3bc", "maicq"],
)
def test_baseline_resumes_to_an_identical_next_update(variant, spec):
    b = random_batch(spec, 64, seed=2)
    cfg = CoreConfig(variant=variant, **SMALL)
    a = PLCQLUpdater(cfg, spec, seed=11)
    for _ in range(3):
        a.update(b)
    state = a.state_dict()
    expected = a.update(b).metrics()
    c = PLCQLUpdater(cfg, spec, seed=999)
    c.load_state_dict(state)
    got = c.update(b).metrics()
    same = {k: v for k, v in got.items() if not (isinstance(v, float) and math.isnan(v))}
    assert same == {k: expected[k] for k in same}
    for x, y in zip(a.nets.parameters(), c.nets.parameters()):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
