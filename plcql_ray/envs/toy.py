"""``toy/par-coverage``: a testbed where the best number of replaced agents is known and
depends on the state (docs/par-testbed.md).

Episodes are two steps. At *start* the team's joint action chooses where to go: to a
*risky* state with probability sigmoid(SLOPE x mean action), else to a *safe* one whose
reward is ``SAFE`` whatever the agents do (smooth, so that the start's actors follow the
critic's gradient to whichever side it values more, and can come back). The step in the
second state pays its reward and ends the episode. Each episode has a *kind*, drawn at
reset and seen by every agent (one-hot with the position); the kinds differ only in the
risky state:

- ``covered``: r = mean_i a_i. The data's joint actions spread around a poor mode
  (a_i = -0.5) and reach the good corner (every a_i = 1, r = 1 > SAFE) only together, so
  a target that replaces every agent (k = n) sees the corner's value and goes risky; one
  that replaces one agent sees (1 - 0.5 (n - 1)) / n < SAFE and stays safe.
- ``sparse``: r = 0.15 + 0.28 sum_i d_i - 0.5 sum_{i<j} d_i d_j with d_i = max(a_i, 0).
  The data holds one joint mode (every a_i = 0, r = 0.15) and each agent's own deviation
  (at most r = 0.43 < SAFE); a joint deviation is out of the data, where a critic that
  extrapolates the single deviations sees more than SAFE (additively 0.15 + 0.28 n) but
  the reward falls (-0.51 at the corner for n = 3). Replacing one agent keeps the target
  near the data and stays safe; replacing all walks into the trap.

So the best fixed k is 1 in sparse episodes and n in covered ones, and a PAR policy that
picks k per state beats both.

``toy/par-agents`` adds a third kind where coverage differs by *agent*:

- ``uneven``: r = mean_{i >= 1} a_i; agent 0's action does not matter. Agents 1..n-1
  behave as in ``covered`` (the good corner only together), agent 0 always at one point
  (a_0 ~ N(0, 0.03)), so the critic never sees agent 0's action vary and whatever it says
  of a_0 elsewhere is extrapolation. The best target replaces agents 1..n-1 and keeps
  agent 0's logged action: a uniformly random subset of n - 1 agents includes agent 0 in
  n - 1 draws of n, and k = n always does. A deterministic policy's true value is exact
(``exact_values``): the episode is deterministic given its kind.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from plcql_ray.envs.task import Task, TaskSpec, register_task

SAFE = 0.5
SLOPE = 6.0  # P(risky | start) = sigmoid(SLOPE mean_i a_i): 0.9975 at every a_i = 1
# the sparse risky reward: base + gain sum_i d_i - clash sum_{i<j} d_i d_j
SPARSE_BASE, SPARSE_GAIN, SPARSE_CLASH = 0.15, 0.28, 0.5
KINDS = ("covered", "sparse")
AGENT_KINDS = ("covered", "sparse", "uneven")  # toy/par-agents
POSITIONS = ("start", "safe", "risky")
COVERED_MODE = -0.5


def risky_reward(kind: str, a: np.ndarray) -> np.ndarray:
    """Reward in the risky state of ``kind`` for joint actions ``a`` (..., n)."""
    a = np.asarray(a, np.float64)
    if kind == "covered":
        return a.mean(-1)
    if kind == "uneven":
        return a[..., 1:].mean(-1)
    if kind == "sparse":
        d = np.maximum(a, 0.0)
        s = d.sum(-1)
        pairs = 0.5 * (s * s - (d * d).sum(-1))  # sum over i < j of d_i d_j
        return SPARSE_BASE + SPARSE_GAIN * s - SPARSE_CLASH * pairs
    raise ValueError(f"unknown kind {kind!r}")


def optimal_value(kind: str, n: int) -> float:
    """max over policies of the episode's return, by kind (the second step's reward)."""
    p = float(p_risky(np.ones(n)))
    if kind in ("covered", "uneven"):  # go risky as surely as the start allows, every agent to 1
        return p * 1.0 + (1 - p) * SAFE
    # sparse: the best risky joint action (one full deviation, SPARSE_BASE + SPARSE_GAIN)
    # is below SAFE, so stay safe as surely as the start allows
    return (1 - p) * (SPARSE_BASE + SPARSE_GAIN) + p * SAFE


def p_risky(a_start: np.ndarray) -> np.ndarray:
    """P(risky | the start's joint actions (..., n))."""
    return 1.0 / (1.0 + np.exp(-SLOPE * np.asarray(a_start, np.float64).mean(-1)))


def random_value(kind: str, n: int) -> float:
    """Expected return of the uniform-random policy: P(risky) is 1/2 by symmetry of the
    mean action, and E[d] = 1/4, E[d_i d_j] = 1/16 for independent uniform a."""
    if kind in ("covered", "uneven"):
        risky = 0.0
    else:
        risky = SPARSE_BASE + SPARSE_GAIN * n / 4 - SPARSE_CLASH * (n * (n - 1) / 2) / 16
    return 0.5 * SAFE + 0.5 * risky


class ParCoverageEnv:
    """The testbed as a PettingZoo ``ParallelEnv`` (two steps, one kind per episode)."""

    metadata = {"name": "par_coverage_v0", "render_modes": []}

    def __init__(self, n: int, kinds: tuple[str, ...] = KINDS):
        import gymnasium as gym

        self.n, self.kinds = n, kinds
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._obs_dim = len(kinds) * len(POSITIONS)
        self._obs_space = gym.spaces.Box(0.0, 1.0, (self._obs_dim,), np.float32)
        self._act_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._rng = np.random.default_rng()
        self.kind = 0
        self.pos = 0  # index into POSITIONS; -1 after the episode's end

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def _obs(self) -> dict[str, np.ndarray]:
        o = np.zeros(self._obs_dim, np.float32)
        if self.pos >= 0:
            o[self.kind * len(POSITIONS) + self.pos] = 1.0
        return {a: o.copy() for a in self.possible_agents}

    def state(self) -> np.ndarray:
        return self._obs()[self.possible_agents[0]]

    def reset(self, seed: int | None = None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.kind = int(self._rng.integers(len(self.kinds)))
        self.pos = 0
        self.agents = list(self.possible_agents)
        return self._obs(), {a: {"kind": self.kinds[self.kind]} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]):
        a = np.array([float(np.asarray(actions[ag]).reshape(-1)[0]) for ag in self.possible_agents])
        a = np.clip(a, -1.0, 1.0)
        if self.pos == 0:
            r, done = 0.0, False
            risky = self._rng.random() < float(p_risky(a))
            self.pos = POSITIONS.index("risky" if risky else "safe")
        else:
            r = (
                SAFE
                if POSITIONS[self.pos] == "safe"
                else float(risky_reward(self.kinds[self.kind], a))
            )
            done, self.pos = True, -1
        obs = self._obs()
        rew = {ag: r for ag in self.possible_agents}
        term = {ag: done for ag in self.possible_agents}
        trunc = {ag: False for ag in self.possible_agents}
        info = {ag: {} for ag in self.possible_agents}
        if done:
            self.agents = []
        return obs, rew, term, trunc, info

    def close(self) -> None:
        pass


def coverage_policy(
    n: int, kinds: tuple[str, ...] = KINDS
) -> Callable[[np.ndarray, np.ndarray | None, np.random.Generator], np.ndarray]:
    """The data's behaviour (``Policy``): uniform at start and in the safe state; in
    covered risky states 70% of joint actions near the poor mode (each a_i ~ N(-0.5, 0.3))
    and 30% uniform (in uneven ones the same for agents 1..n-1, agent 0 at
    N(0, 0.03)); in sparse risky states the joint mode (a_i ~ N(0, 0.03)) with one
    agent, drawn uniformly, deviating to U(-1, 1) in 80% of them."""
    P = len(POSITIONS)

    def act(obs: np.ndarray, legal, rng: np.random.Generator) -> np.ndarray:
        hot = int(np.argmax(obs[0]))
        kind, pos = kinds[hot // P], POSITIONS[hot % P]
        if pos != "risky":
            a = rng.uniform(-1, 1, n)
        elif kind in ("covered", "uneven"):
            a = (
                np.clip(rng.normal(COVERED_MODE, 0.3, n), -1, 1)
                if rng.random() < 0.7
                else rng.uniform(-1, 1, n)
            )
            if kind == "uneven":  # agent 0 at one point whatever the others do
                a[0] = np.clip(rng.normal(0.0, 0.03), -1, 1)
        else:
            a = np.clip(rng.normal(0.0, 0.03, n), -1, 1)
            if rng.random() < 0.8:
                a[rng.integers(n)] = rng.uniform(-1, 1)
        return a.astype(np.float32)[:, None]

    return act


class ParCoverageTask(Task):
    qualities = ("coverage",)

    def __init__(
        self, n: int = 3, kinds: tuple[str, ...] = KINDS, task_id: str = "toy/par-coverage"
    ):
        self.n, self.kinds = n, kinds
        obs = len(kinds) * len(POSITIONS)
        rand = float(np.mean([random_value(k, n) for k in kinds]))
        best = float(np.mean([optimal_value(k, n) for k in kinds]))
        self.spec = TaskSpec(
            task_id=task_id,
            agent_ids=tuple(f"agent_{i}" for i in range(n)),
            obs_sizes=(obs,) * n,
            action_kind="continuous",
            action_sizes=(1,) * n,
            action_low=((-1.0,),) * n,
            action_high=((1.0,),) * n,
            state_size=obs,
            episode_length=2,
            reward="the shared reward of the second step (every agent's is the same)",
            state="one-hot of the episode's kind and position (every agent sees it)",
            env_settings={
                "env": "plcql_ray.envs.toy.ParCoverageEnv",
                "n": n,
                "kinds": list(kinds),
                "safe": SAFE,
            },
            # exact: the uniform-random policy's expected return and the optimum
            reference_returns={"random": rand, "expert": best},
        )

    def make_env(self, seed: int | None = None):
        return ParCoverageEnv(self.n, self.kinds)

    def state(self, env, obs: dict[str, np.ndarray]) -> np.ndarray:
        return env.state()

    def team_reward(self, agent_rewards: np.ndarray) -> float:
        return float(agent_rewards[0])

    def scripted_behaviour(self, quality: str):
        if quality != "coverage":
            return None
        return (
            coverage_policy(self.n, self.kinds),
            "coverage: uniform at start and safe; covered risky states around a poor "
            "mode (70%) or uniform (30%); sparse risky states at one joint mode with "
            "one agent's own deviation (80%)"
            + (
                "; uneven risky states as covered for agents 1..n-1, agent 0 at one point"
                if "uneven" in self.kinds
                else ""
            ),
        )

    # ---- exact evaluation ---------------------------------------------------------------
    def observation(self, kind: str, position: str) -> np.ndarray:
        o = np.zeros(len(self.kinds) * len(POSITIONS), np.float32)
        o[self.kinds.index(kind) * len(POSITIONS) + POSITIONS.index(position)] = 1.0
        return o

    def exact_values(self, act: Callable[[np.ndarray], np.ndarray]) -> dict[str, float]:
        """The exact expected return of the deterministic joint policy ``act`` (obs
        (B, n, O) -> actions (B, n, 1)) per kind, and their mean (episodes draw kinds
        uniformly): P(risky) from the start's actions times the risky reward of the
        policy's actions there, plus the rest times SAFE."""
        P = len(POSITIONS)
        obs = np.stack(
            [
                np.repeat(self.observation(k, p)[None], self.n, 0)
                for k in self.kinds
                for p in POSITIONS
            ]
        )
        a = np.clip(np.asarray(act(obs), np.float64)[..., 0], -1, 1)  # (K*P, n)
        out = {}
        for i, k in enumerate(self.kinds):
            p = float(p_risky(a[i * P]))
            out[k] = p * float(risky_reward(k, a[i * P + 2])) + (1 - p) * SAFE
        out["mean"] = float(np.mean([out[k] for k in self.kinds]))
        return out

    def risky_state(self, kind: str) -> np.ndarray:
        """The critic's state in the risky state of ``kind`` (where k matters)."""
        return self.observation(kind, "risky")


register_task(r"toy/par-coverage", "toy/par-coverage", lambda m: ParCoverageTask(3))
register_task(
    r"toy/par-coverage-n(?P<n>[1-9][0-9]*)",
    "toy/par-coverage-n6",
    lambda m: ParCoverageTask(int(m["n"]), task_id=f"toy/par-coverage-n{m['n']}"),
)
register_task(
    r"toy/par-agents",
    "toy/par-agents",
    lambda m: ParCoverageTask(3, AGENT_KINDS, task_id="toy/par-agents"),
)
register_task(
    r"toy/par-agents-n(?P<n>[2-9]|[1-9][0-9]+)",
    "toy/par-agents-n6",
    lambda m: ParCoverageTask(int(m["n"]), AGENT_KINDS, task_id=f"toy/par-agents-n{m['n']}"),
)
