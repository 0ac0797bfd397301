"""The one place that steps environments.

Dataset collection, evaluation of trained actors, reference returns of behaviour
policies and the online behaviour trainer all see a task's environment the same way:

- observations padded to the widest agent, ``(n, O)`` float32 (``AgentSlots``);
- legal-action masks from the task (discrete tasks), ``(n, K)`` bool;
- the fixed agents (frozen opponents) acting through the policy the caller hands over
  (``TaskEnv(task, opponent=...)``: the task holds no policy of its own);
- one end-of-episode rule (``episode_end``): *terminated* when every learning agent
  terminated, *truncated* otherwise when any learning agent was truncated or the env
  has no agents left;
- the team reward from the learning agents' rewards (``Task.team_reward``).

``run_episode`` is the episode loop; the behaviour trainer, which steps continuously
across episodes, uses ``TaskEnv.reset``/``step`` directly.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from plcql_ray.envs.task import Task

# policy(obs (n, O) float32, legal (n, K) bool | None, rng) -> actions (n, A) or (n,)
Policy = Callable[[np.ndarray, np.ndarray | None, np.random.Generator], np.ndarray]


class MeanActor(Protocol):
    """What acts for the fixed agents: deterministic actions from padded observations."""

    def mean_action(self, obs: np.ndarray, legal: np.ndarray | None = None) -> np.ndarray: ...


@dataclass(frozen=True)
class AgentSlots:
    """A group of agents (the learners, or the fixed opponents) and their padded layout."""

    ids: tuple[str, ...]
    obs_sizes: tuple[int, ...]
    discrete: bool
    act_sizes: tuple[int, ...]  # true action dims per agent (continuous)

    @property
    def obs_width(self) -> int:
        return max(self.obs_sizes)

    def pad_obs(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """(n, obs_width) float32, zeros beyond each agent's own size."""
        out = np.zeros((len(self.ids), self.obs_width), np.float32)
        for i, a in enumerate(self.ids):
            out[i, : self.obs_sizes[i]] = obs[a]
        return out

    def env_actions(self, a: np.ndarray) -> dict[str, Any]:
        """Padded joint actions -> the env's per-agent action dict."""
        if self.discrete:
            return {ag: int(a[i]) for i, ag in enumerate(self.ids)}
        return {ag: a[i, : self.act_sizes[i]] for i, ag in enumerate(self.ids)}

    @classmethod
    def from_spaces(cls, ids, obs_spaces, act_spaces) -> AgentSlots:
        import gymnasium as gym

        discrete = all(isinstance(s, gym.spaces.Discrete) for s in act_spaces)
        return cls(
            tuple(ids),
            tuple(int(o.shape[0]) for o in obs_spaces),
            discrete,
            tuple(1 if discrete else int(s.shape[0]) for s in act_spaces),
        )


def learner_slots(task: Task) -> AgentSlots:
    spec = task.spec
    return AgentSlots(
        tuple(spec.agent_ids),
        tuple(spec.obs_sizes),
        spec.action_kind == "discrete",
        tuple(spec.action_sizes),
    )


def opponent_slots(task: Task) -> AgentSlots | None:
    if not task.opponent_ids:
        return None
    A = task.opponent_bounds()[0].shape[1]
    return AgentSlots(
        tuple(task.opponent_ids),
        tuple(task.opponent_obs_sizes),
        False,
        (A,) * len(task.opponent_ids),
    )


def episode_end(
    term: Mapping[str, Any], trunc: Mapping[str, Any], agent_ids, env
) -> tuple[bool, bool]:
    """(terminated, truncated) after a step; at most one is True."""
    terminated = all(bool(term[a]) for a in agent_ids)
    truncated = (not terminated) and (any(bool(trunc[a]) for a in agent_ids) or not env.agents)
    return terminated, truncated


@dataclass
class StepResult:
    obs: dict[str, np.ndarray]  # the env's raw next observations
    rewards: dict[str, Any]  # the env's raw rewards, every agent
    agent_rewards: np.ndarray  # (n,) float32, the learning agents'
    opponent_rewards: np.ndarray | None  # (n_opp,) float32
    team_reward: np.float32
    terminated: bool
    truncated: bool

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


class TaskEnv:
    """A task's environment as the offline pipeline sees it (see the module doc).

    ``opponent``: what acts for the task's fixed agents (its ``mean_action``), required
    when the task has any; a caller may instead pass the fixed agents' actions to
    ``step`` (the behaviour trainer, while it trains them).
    """

    def __init__(self, task: Task, opponent: MeanActor | None = None, env=None):
        self.task = task
        self.env = env if env is not None else task.make_env()
        self.learners = learner_slots(task)
        self.opponents = opponent_slots(task)
        self.opponent = opponent
        self.obs: dict[str, np.ndarray] = {}

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        self.obs, _ = self.env.reset(seed=seed)
        return self.obs

    def observe(self, obs: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """The learners' padded observations (n, O)."""
        return self.learners.pad_obs(self.obs if obs is None else obs)

    def observe_opponents(self) -> np.ndarray:
        return self.opponents.pad_obs(self.obs)

    def legal(self) -> np.ndarray | None:
        return self.task.legal_actions(self.env, self.obs)

    def state(self) -> np.ndarray:
        return self.task.state(self.env, self.obs)

    def step(self, actions: np.ndarray, opponent_actions: np.ndarray | None = None) -> StepResult:
        act = self.learners.env_actions(actions)
        if self.opponents is not None:
            if opponent_actions is None:
                if self.opponent is None:
                    raise ValueError(
                        f"task {self.task.spec.task_id!r} has fixed agents "
                        f"{self.opponents.ids}: give TaskEnv an opponent policy"
                    )
                opponent_actions = self.opponent.mean_action(self.observe_opponents())
            act.update(self.task.opponent_env_actions(opponent_actions))
        obs2, rew, term, trunc, _ = self.env.step(act)
        ids = self.learners.ids
        r_i = np.array([rew[a] for a in ids], np.float32)
        r_o = (
            None
            if self.opponents is None
            else np.array([rew[a] for a in self.opponents.ids], np.float32)
        )
        terminated, truncated = episode_end(term, trunc, ids, self.env)
        self.obs = obs2
        return StepResult(
            obs2, rew, r_i, r_o, np.float32(self.task.team_reward(r_i)), terminated, truncated
        )

    def close(self) -> None:
        self.env.close()


EPISODE_KEYS = (
    "state",
    "obs",
    "actions",
    "reward",
    "agent_rewards",
    "next_state",
    "next_obs",
    "terminated",
    "truncated",
)


def run_episode(
    tenv: TaskEnv,
    policy: Policy,
    rng: np.random.Generator,
    seed: int | None = None,
    record: bool = True,
) -> dict[str, np.ndarray]:
    """One episode. ``record``: every step's arrays (the dataset writer's
    ``add_episode`` keys, plus legal masks on discrete tasks); otherwise only
    ``reward`` (the team reward per step, float32), which is all a return needs."""
    discrete = tenv.learners.discrete
    tenv.reset(seed=seed)
    keys = EPISODE_KEYS + (("legal_actions", "next_legal_actions") if discrete else ())
    ep: dict[str, list] = {k: [] for k in (keys if record else ("reward",))}
    o, legal = tenv.observe(), tenv.legal()
    state = tenv.state() if record else None
    while True:
        a = policy(o, legal, rng)
        step = tenv.step(a)
        o2 = tenv.observe()
        legal2 = tenv.legal() if discrete else None
        ep["reward"].append(step.team_reward)
        if record:
            state2 = tenv.state()
            for k, v in (
                ("state", state),
                ("obs", o),
                ("actions", a),
                ("agent_rewards", step.agent_rewards),
                ("next_state", state2),
                ("next_obs", o2),
                ("terminated", step.terminated),
                ("truncated", step.truncated),
            ):
                ep[k].append(v)
            if discrete:
                ep["legal_actions"].append(legal)
                ep["next_legal_actions"].append(legal2)
            state = state2
        if step.done:
            break
        o, legal = o2, legal2
    return {k: np.asarray(v) for k, v in ep.items()}


def episode_returns(
    tenv: TaskEnv, policy: Policy, episodes: int, seed: int, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Team return of each of ``episodes`` episodes (float64 array); only the first
    reset is seeded, with ``seed``; ``rng`` defaults to ``default_rng(seed)``."""
    rng = np.random.default_rng(seed) if rng is None else rng
    return np.array(
        [
            float(
                run_episode(tenv, policy, rng, seed=seed if i == 0 else None, record=False)[
                    "reward"
                ].sum()
            )
            for i in range(episodes)
        ]
    )


def episode_outcomes(
    tenv: TaskEnv, policy: Policy, episodes: int, seed: int, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Team returns as ``episode_returns``, plus each episode's win flag on tasks whose
    environment reports one (``env.won``, e.g. SMAX); None elsewhere."""
    returns, _, wins = episode_records(tenv, policy, episodes, seed, rng)
    return returns, wins


def episode_records(
    tenv: TaskEnv, policy: Policy, episodes: int, seed: int, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``episode_outcomes`` with each episode's length (steps) as well: (returns,
    lengths, wins or None)."""
    rng = np.random.default_rng(seed) if rng is None else rng
    returns, lengths, wins = [], [], []
    for i in range(episodes):
        ep = run_episode(tenv, policy, rng, seed=seed if i == 0 else None, record=False)
        returns.append(float(ep["reward"].sum()))
        lengths.append(len(ep["reward"]))
        wins.append(getattr(tenv.env, "won", None))
    has = all(w is not None for w in wins)
    return (
        np.array(returns),
        np.array(lengths, np.int64),
        np.array(wins, dtype=bool) if has else None,
    )


def vector_outcomes(
    vec,
    policy,
    episodes: int,
    seed: int,
    rng: np.random.Generator | None = None,
    lengths: list | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Returns and win flags of ``episodes`` episodes played ``vec.num_envs`` at a time on
    a vectorised env (``task.make_vec_env``, e.g. ``SMAXVecEnv``: ``reset(seed)`` ->
    (obs, state, legal); ``step(actions)`` -> (obs, state, legal, reward, terminated,
    truncated, won), resetting finished episodes itself).

    ``policy(obs (B, n, O), avail (B, n, K), rng) -> (B, n)`` actions. Each env plays a
    fixed share of the episodes (so short battles are not over-represented); envs that
    have played theirs keep stepping, unrecorded, until all are done. Returns
    (returns, wins, env steps taken); ``lengths``, a list, receives each recorded
    episode's length in the same order.
    """
    B = vec.num_envs
    rng = np.random.default_rng(seed) if rng is None else rng
    quota = np.array([episodes // B + (1 if i < episodes % B else 0) for i in range(B)])
    per_env: list[list[tuple[float, bool, int]]] = [[] for _ in range(B)]
    o, _, av = vec.reset(seed)
    ret = np.zeros(B)
    length = np.zeros(B, np.int64)
    steps = 0
    while any(len(per_env[i]) < quota[i] for i in range(B)):
        o, _, av, r, term, trunc, won = vec.step(policy(o, av, rng))
        steps += B
        ret += r
        length += 1
        for i in np.flatnonzero(term | trunc):
            if len(per_env[i]) < quota[i]:
                per_env[i].append((float(ret[i]), bool(won[i]), int(length[i])))
            ret[i] = 0.0
            length[i] = 0
    rows = [x for env_rows in per_env for x in env_rows]
    if lengths is not None:
        lengths.extend(x[2] for x in rows)
    return (np.array([x[0] for x in rows]), np.array([x[1] for x in rows], bool), steps)


def random_policy_batch(task: Task) -> Policy:
    """``random_policy`` for a batch of teams (discrete): legal (B, n, K) -> (B, n)."""
    if task.spec.action_kind != "discrete":
        raise ValueError("random_policy_batch is for discrete tasks")

    def act(obs, legal, rng):
        c = np.cumsum(legal / legal.sum(axis=-1, keepdims=True), axis=-1)
        u = rng.random((*legal.shape[:-1], 1))
        return np.minimum((c < u).sum(axis=-1), legal.shape[-1] - 1).astype(np.int64)

    return act


def random_policy(task: Task) -> Policy:
    """Uniform over each agent's action box (continuous) or legal actions (discrete)."""
    spec = task.spec
    if spec.action_kind == "continuous":
        low, high = spec.padded_bounds()

        def act(obs, legal, rng):
            return rng.uniform(low, high).astype(np.float32)
    else:

        def act(obs, legal, rng):
            p = legal / legal.sum(axis=1, keepdims=True)
            return np.array([rng.choice(len(pi), p=pi) for pi in p], np.int64)

    return act
