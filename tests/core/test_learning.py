"""Learning sanity on tiny problems built here."""

from __future__ import annotations

import torch

from plcql_ray.core.batch import Batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import PARPolicy
from plcql_ray.core.par import sample_categorical
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.speed.ppo import par_ppo_update
from plcql_ray.core.update import PLCQLUpdater


def test_par_policy_learns_state_dependent_k():
    """Contextual bandit: k = 1 pays in context A, k = 3 in context B."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    n, S = 3, 4
    par = PARPolicy(S, n, (32, 32))
    opt = torch.optim.Adam(par.parameters(), lr=3e-3)
    cfg = CoreConfig(ppo_epochs=4)
    payoff = torch.tensor([[1.0, 0.2, 0.0], [0.0, 0.2, 1.0]])  # rows: context A, B
    for _ in range(150):
        ctx = torch.randint(0, 2, (256,), generator=g)
        s = torch.nn.functional.one_hot(ctx, S).float() + 0.05 * torch.randn(256, S, generator=g)
        with torch.no_grad():
            logits = par.logits(s)
            k = sample_categorical(logits, g) + 1
            logp_old = torch.log_softmax(logits, -1).gather(1, (k - 1)[:, None])[:, 0]
        r = payoff[ctx, k - 1] + 0.1 * torch.randn(256, generator=g)
        par_ppo_update(par, opt, s, k, logp_old, r, None, cfg)
    with torch.no_grad():
        p = torch.softmax(par.logits(torch.eye(S)[:2]), -1)
    assert p[0, 0] > 0.85, p  # context A -> k = 1
    assert p[1, 2] > 0.85, p  # context B -> k = 3


def _additive_critic(up: PLCQLUpdater) -> None:
    """Q(s, a) = 5 [a_1 = 1] + 5 [a_2 = 1]: the additive generalisation a function
    approximator makes from data where each agent's deviation alone is worth 5."""
    q = up.nets.critic_target
    with torch.no_grad():
        for p in q.parameters():
            p.zero_()
        q.w_a[:, 0, 1, 0] = 1.0  # hidden unit 0 fires when agent 0 plays action 1
        q.w_a[:, 1, 1, 1] = 1.0  # hidden unit 1 fires when agent 1 plays action 1
        q.layers[0].weight[:, 0, 0] = 5.0
        q.layers[0].weight[:, 1, 0] = 5.0
    up.nets.critic.load_state_dict(q.state_dict())


def _matrix_game() -> tuple[AgentSpec, Batch]:
    """Two agents, two actions, one transition s -> s' repeated: the data's actions are
    (0, 0) at s and at s' (the game the next two tests play)."""
    spec = AgentSpec.discrete_agents(2, 2, 2, 2)
    B = 512
    zeros = torch.zeros(B, 2, dtype=torch.int64)
    return spec, Batch(
        state=torch.tensor([[1.0, 0.0]]).expand(B, 2),
        obs=torch.zeros(B, 2, 2),
        actions=zeros,
        reward=torch.zeros(B),
        next_state=torch.tensor([[0.0, 1.0]]).expand(B, 2),
        next_obs=torch.zeros(B, 2, 2),
        next_actions=zeros,
        has_next=torch.ones(B, dtype=torch.bool),
        terminated=torch.zeros(B),
        legal=torch.ones(B, 2, 2, dtype=torch.bool),
        next_legal=torch.ones(B, 2, 2, dtype=torch.bool),
    )


def _train_actors(up: PLCQLUpdater, b: Batch) -> None:
    """The real actor loss against the frozen critic, then the target actors copied."""
    for _ in range(60):
        up.actor_opt.zero_grad()
        up.actor_objective.loss(b, torch.nn.functional.one_hot(b.actions, 2).float())[0].backward()
        up.actor_opt.step()
    up.nets.actor_target.load_state_dict(up.nets.actor.state_dict())


def test_full_replacement_overestimates_ood_joint_action_par_does_not():
    """Matrix game with sparse joint-action coverage.

    Two agents, two actions. The data cover (0,0) -> 0, (1,0) -> 5 and (0,1) -> 5; the
    joint action (1,1) never occurs (its true value is -20, a collision). The behaviour
    policy plays (0,0) at s'. A critic that generalises additively rates (1,1) at 10.
    Each actor, trained with PLCQL's actor loss against the dataset's other action,
    learns to play 1. The full-replacement target (k = n) then evaluates the unseen
    (1,1) and bootstraps 10; the PAR target with k = 1 evaluates (1,0) or (0,1), both in
    the data, and bootstraps their true value 5.
    """
    spec, b = _matrix_game()
    gamma = 0.9
    results = {}
    for variant, k in (("k-n", None), ("fixed-k", 1)):
        cfg = CoreConfig(
            variant=variant,
            k=k,
            ensemble_size=2,
            critic_hidden=(2,),
            actor_hidden=(8,),
            gamma=gamma,
            actor_lr=0.05,
            actor_entropy=0.0,
        )
        up = PLCQLUpdater(cfg, spec, seed=0)
        _additive_critic(up)
        _train_actors(up, b)
        greedy = up.nets.act(torch.zeros(1, 2, 2))
        assert greedy.tolist() == [[1, 1]]  # each agent's best response to the data is 1
        tgt = up.par_target(b)
        results[variant] = (tgt.y.mean().item(), tgt.mask.sum(1))
    y_full, k_full = results["k-n"]
    y_par, k_par = results["fixed-k"]
    assert (k_full == 2).all() and (k_par == 1).all()
    assert abs(y_full - gamma * 10.0) < 0.2  # the OOD (1,1): overestimated (true -20)
    assert abs(y_par - gamma * 5.0) < 0.2  # in-distribution joint actions: true value 5


def test_the_papers_bandit_reward_drives_pi_par_to_k_equals_n_on_the_matrix_game():
    """What Algorithm 1's reward does on the game above (docs/algorithm.md): with the
    actors at their best response (1, 1) and the additive critic, the reward
    w Q_1(s', a'(k)) is 10 for k = 2 (the unseen joint action) against 5 for k = 1, and
    the ensemble agrees (u = 0, w = 1) whatever T, so PPO moves pi_par to k = n: the
    out-of-data joint action the previous test shows k = 1 avoids. A change to the
    paper's path that alters this shows here."""
    from plcql_ray.core import losses

    spec, b = _matrix_game()
    for temperature in (1.0, 100.0):
        cfg = CoreConfig(
            variant="plcql",
            ensemble_size=2,
            critic_hidden=(2,),
            actor_hidden=(8,),
            actor_lr=0.05,
            actor_entropy=0.0,
            temperature=temperature,
            par_lr=3e-3,
        )
        up = PLCQLUpdater(cfg, spec, seed=0)
        _additive_critic(up)
        _train_actors(up, b)
        for _ in range(60):  # steps (1), (3) and (5) of the update, the critic frozen
            tgt = up.par_target(b)
            with torch.no_grad():
                q = up.nets.critic(b.next_state, tgt.a_next)  # (E, B)
                u = q.std(dim=0, unbiased=False)
                r = losses.bandit_reward(q[0], u, temperature, weighted=True, form="paper")
            par_ppo_update(
                up.nets.par, up.par_opt, b.next_state, tgt.k, tgt.logp_old, r, b.has_next, cfg
            )
        with torch.no_grad():
            p = torch.softmax(up.nets.par.logits(b.next_state[:1]), -1)[0]
        assert p[1] > 0.95, (temperature, p)  # k = n = 2
