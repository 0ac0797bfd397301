"""The PAR testbed's findings, kept as tests (docs/par-testbed.md; the 10-seed figures are
in docs/results/studies/par_testbed.md): the premise (k = 1 is right in sparse states,
k = n in covered ones), Algorithm 1's reward collapsing pi_par to k = n, and the
coverage-priced reward choosing per state. One seed each, the grid's settings."""

from __future__ import annotations

import pytest

from plcql_ray.experiments.testbed import run_trial

TASK = "toy/par-coverage"
BASE = {"ensemble_size": 4, "alpha": 0.0}
UPDATES = 1500


@pytest.fixture(scope="module")
def dataset():
    from plcql_ray.data.cache import ensure_dataset

    return str(ensure_dataset(TASK, "coverage", progress=False))


@pytest.fixture(scope="module")
def finals(dataset):
    """The final evaluation of each variant (seed 0)."""
    variants = {
        "k1": {"variant": "fixed-k", "k": 1},
        "kn": {"variant": "k-n"},
        "paper": {"variant": "plcql", "temperature": 1.0},
        "coverage": {"variant": "plcql", "bandit_reward": "coverage-priced", "coverage_price": 0.1},
    }
    out = {}
    for name, v in variants.items():
        *_, last = run_trial(TASK, dataset, {**BASE, **v}, 0, UPDATES, UPDATES // 2, batch_size=128)
        out[name] = last
    return out


def chooses_per_state(final, n: int = 3) -> bool:
    """Item 4's property: E[k | covered] >= n - 0.5 and E[k | sparse] <= 1.5."""
    ek = {k: v for k, v in final["metrics"].items() if k.startswith("par/expected_k_")}
    return ek["par/expected_k_covered"] >= n - 0.5 and ek["par/expected_k_sparse"] <= 1.5


def test_premise_k1_wins_in_sparse_states_and_kn_in_covered_ones(finals):
    k1, kn = finals["k1"]["values"], finals["kn"]["values"]
    # the start's actors lean to the side their critic values (P(risky) is smooth in them)
    assert k1["sparse"] == pytest.approx(0.5, abs=0.05) and kn["sparse"] < 0.0  # the trap
    assert kn["covered"] > 0.95 and k1["covered"] == pytest.approx(0.5, abs=0.05)  # safe


def test_the_papers_reward_collapses_pi_par_to_k_equals_n(finals):
    """Algorithm 1's r = w Q_1(s', a'(k)) rises with k in both kinds (the critic
    extrapolates the single deviations), so pi_par goes to k = n in the sparse state too
    and the actors walk into the trap, as k = n's do."""
    f = finals["paper"]
    assert f["metrics"]["par/expected_k_covered"] > 2.9
    assert f["metrics"]["par/expected_k_sparse"] > 2.5
    assert f["values"]["sparse"] < 0.0
    assert not chooses_per_state(f)


def test_forced_k_fails_the_choice_property(finals):
    """Item 4's property is false for a target forced to either end (and for the paper's
    reward above): it can only hold for a reward that picks k per state. E[k] is measured
    from the updater's own target draws in each risky state, not read from the config."""
    for name, n_replaced in (("kn", 3.0), ("k1", 1.0)):
        ek = finals[name]["metrics"]
        assert ek["par/expected_k_covered"] == ek["par/expected_k_sparse"] == n_replaced
        assert not chooses_per_state(finals[name])


def test_e_k_and_who_is_replaced_are_measured_from_the_targets_draws(dataset):
    """Through ``PLCQLUpdater.par_target`` itself, leaving the training RNG where it was:
    k = 2 of 3 replaces each agent two times in three; an untrained PAR policy (near
    uniform over k = 1..3) replaces two agents on average, each about as often."""
    from plcql_ray.experiments.testbed import TestbedTrial

    t = TestbedTrial(TASK, dataset, {**BASE, "variant": "fixed-k", "k": 2}, 0, 128)
    before = t.up.gen.get_state()
    draws = t.target_draws("sparse")
    assert (t.up.gen.get_state() == before).all()
    assert draws.shape == (8192, 3) and (draws.sum(-1) == 2).all()
    rates = t.replacement_rates()["covered"]
    assert all(abs(r - 2 / 3) < 0.02 for r in rates)
    p = TestbedTrial(TASK, dataset, {**BASE, "variant": "plcql"}, 0, 128)
    ek = p.expected_k()
    assert all(abs(v - 2.0) < 0.1 for v in ek.values())
    assert all(abs(r - ek["covered"] / 3) < 0.03 for r in p.replacement_rates()["covered"])


def test_the_coverage_priced_reward_chooses_per_state_and_beats_both_fixed_k(finals):
    """Item 4: pi_par picks k = n where the policy's joint action is in the data and
    k = 1 where it is not, and the actors' exact value beats fixed k = 1 and k = n."""
    f = finals["coverage"]
    assert chooses_per_state(f)
    v = finals["coverage"]["values"]
    assert v["covered"] > 0.9  # it takes the covered corner, which k = 1 cannot see
    assert v["sparse"] > 0.0  # and does not walk into the trap k = n walks into
    assert v["mean"] > max(finals["k1"]["values"]["mean"], finals["kn"]["values"]["mean"]) + 0.05


@pytest.fixture(scope="module")
def agent_finals():
    """toy/par-agents (an uneven kind where agent 0's action is always at one point): the
    coverage-priced PAR policy with a uniform subset and with scored agents (seed 0)."""
    from plcql_ray.data.cache import ensure_dataset

    ds = str(ensure_dataset("toy/par-agents", "coverage", progress=False))
    out = {}
    for name, extra in {"uniform": {}, "scored": {"par_agents": "scored"}}.items():
        cfg = {**BASE, "variant": "plcql", "bandit_reward": "coverage-priced", **extra}
        *_, out[name] = run_trial("toy/par-agents", ds, cfg, 0, UPDATES, UPDATES, batch_size=128)
    return out


def keeps_agent_0(final) -> bool:
    """Item 5's property in the uneven state: agent 0 (never moved in the data) is rarely
    replaced, and less than half as often as either of agents 1 and 2 (covered)."""
    m = final["metrics"]
    p0, others = (
        m["par/replaced_uneven_0"],
        min(m["par/replaced_uneven_1"], m["par/replaced_uneven_2"]),
    )
    return p0 < 0.2 and p0 < 0.5 * others


def test_scored_agents_replace_the_covered_agents_and_beat_a_uniform_subset(agent_finals):
    """Item 5: with par_agents scored the PAR policy replaces agents 1 and 2 and keeps
    agent 0's logged action in the uneven state, so the start's actors see the corner's
    value and go there; a uniform subset includes agent 0 (whose novelty the price counts)
    and the PAR policy retreats to k = 1, which cannot see the corner."""
    scored, uniform = agent_finals["scored"], agent_finals["uniform"]
    assert keeps_agent_0(scored)
    assert not keeps_agent_0(uniform)  # a uniform subset cannot have the property
    m = uniform["metrics"]
    # measured over 8,192 draws (standard error <= 0.006 each): equal within sampling
    assert m["par/replaced_uneven_0"] == pytest.approx(m["par/replaced_uneven_1"], abs=0.03)
    assert scored["values"]["uneven"] > 0.9
    assert scored["values"]["uneven"] > uniform["values"]["uneven"] + 0.2
