"""What a task is: its static description (``TaskSpec``), the buildable ``Task``, and
the registration of task families (``register_task``). The families (``envs.mpe``,
``envs.mamujoco``, ``envs.smax``) build on this module; ``envs.registry`` looks tasks
up."""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from plcql_ray.core.config import ConfigError
from plcql_ray.core.spec import AgentSizes

ActionKind = Literal["continuous", "discrete"]


class UnknownTaskError(ConfigError, KeyError):
    """A task id the registry does not know (an input error: the message lists the known
    ones). A KeyError too, for callers that look tasks up like a mapping."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True)
class TaskSpec(AgentSizes):
    """Static description of a task: sizes, bounds, horizon, reference returns."""

    task_id: str
    agent_ids: tuple[str, ...]
    obs_sizes: tuple[int, ...]
    action_kind: ActionKind
    # Continuous: true action dimension per agent. Discrete: 1 per agent.
    action_sizes: tuple[int, ...]
    state_size: int
    episode_length: int
    # Continuous only: per-agent bounds of the true dimensions.
    action_low: tuple[tuple[float, ...], ...] | None = None
    action_high: tuple[tuple[float, ...], ...] | None = None
    # Discrete only: number of actions per agent.
    num_actions: tuple[int, ...] | None = None
    reward: str = "sum of the learning agents' rewards"
    state: str = "concatenation of the learning agents' observations"
    env_settings: dict[str, Any] = field(default_factory=dict, compare=False)
    # Mean episode return of the uniform-random and of the expert policy (>= 100 episodes
    # each); ``None`` until measured. Normalised score = 100 (R - random) / (expert - random).
    reference_returns: dict[str, float | None] = field(
        default_factory=lambda: {"random": None, "expert": None}, compare=False
    )

    def padded_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-agent action bounds padded to ``act_max`` (zeros in padding). Shapes (n, A)."""
        if self.action_kind != "continuous":
            raise ValueError(f"task {self.task_id!r} has discrete actions: no bounds")
        low = np.zeros((self.n_agents, self.act_max), np.float32)
        high = np.zeros((self.n_agents, self.act_max), np.float32)
        for i, (lo, hi) in enumerate(zip(self.action_low, self.action_high)):
            low[i, : len(lo)] = lo
            high[i, : len(hi)] = hi
        return low, high


class Task:
    """A buildable task. Subclasses implement ``make_env`` and ``state``."""

    spec: TaskSpec

    def make_env(self, seed: int | None = None, render_mode: str | None = None):
        """A fresh PettingZoo ParallelEnv (not yet reset); ``render_mode="rgb_array"``
        where the task can draw its frames (``render()`` then returns an (H, W, 3)
        uint8 array)."""
        raise NotImplementedError

    def state(self, env, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Global state (state_size,) float32 for the current step."""
        raise NotImplementedError

    def legal_actions(self, env, obs: dict[str, np.ndarray]) -> np.ndarray | None:
        """Discrete tasks: (n, K) bool legal actions now (default: every action of each
        agent's own count); None for continuous tasks."""
        spec = self.spec
        if spec.action_kind != "discrete":
            return None
        legal = np.zeros((spec.n_agents, spec.num_actions_max), np.bool_)
        for i, k in enumerate(spec.num_actions):
            legal[i, :k] = True
        return legal

    # The dataset qualities ``data build`` makes by default (OMAR's four; SMAX: CFCQL's).
    qualities: tuple[str, ...] = ("random", "medium-replay", "medium", "expert")

    # Agents in the env that do not learn (fixed pre-trained opponents); none by default.
    opponent_ids: tuple[str, ...] = ()
    opponent_obs_sizes: tuple[int, ...] = ()

    def team_reward(self, agent_rewards: np.ndarray) -> float:
        """The dataset's team reward from the learning agents' rewards (default: the sum)."""
        return float(np.sum(agent_rewards))

    def opponent_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Padded (n_opp, A) action bounds of the fixed agents."""
        raise NotImplementedError(f"task {self.spec.task_id!r} has no fixed opponents")

    def opponent_env_actions(self, a: np.ndarray) -> dict[str, np.ndarray]:
        raise NotImplementedError(f"task {self.spec.task_id!r} has no fixed opponents")

    def scripted_behaviour(self, quality: str):
        """A task whose data comes from a designed policy rather than a trained bundle
        (the PAR testbed): ``(Policy, description)`` for ``quality``, else None."""
        return None

    def package_versions(self) -> dict[str, str]:
        """Versions of the packages that define this task's dynamics (recorded in cards)."""
        return {}

    def training_defaults(self) -> dict[str, Any]:
        """How CFCQL trains on this task, where it differs from how the data is stored.

        ``reward_scale``: multiplies the dataset's team reward in the TD target to give
        CFCQL's scale (its target uses one agent's own reward, ``rews[0]``).
        ``state_source``: the critic's state, "env" (the state column) or "obs" (the
        learning agents' observations concatenated, derived at load time).
        """
        return {"reward_scale": 1.0, "state_source": "env"}


_Factory = Callable[[re.Match[str]], Task]
FAMILIES: list[tuple[re.Pattern[str], str, _Factory]] = []
UNAVAILABLE: dict[str, Callable[[], str | None]] = {}  # example -> why not (or None)
_RANKS: dict[str, tuple[int, int]] = {}
BUILTIN_ORDER = ("mpe", "mamujoco", "smax", "toy")  # task-id prefixes, as listings show them
BUILT: dict[str, Task] = {}


def register_task(
    pattern: str,
    example: str,
    factory: _Factory,
    unavailable: Callable[[], str | None] | None = None,
    rank: int | None = None,
) -> None:
    """Register a task family: ``pattern`` is a full-match regex over task ids.
    ``unavailable``: for a family behind an optional extra, says how to install it
    (None when it is installed). ``rank``: its place among its prefix's families in listings
    (default: the order of registration); prefixes list in ``BUILTIN_ORDER``, others
    after them."""
    entry = (re.compile(pattern), example, factory)
    # the built-in families list in one order whichever module a process imports first;
    # within a family prefix, and for any other prefix, in the order of registration
    prefix = example.split("/", 1)[0]
    group = BUILTIN_ORDER.index(prefix) if prefix in BUILTIN_ORDER else len(BUILTIN_ORDER)
    _RANKS[example] = (group, rank if rank is not None else len(FAMILIES))
    FAMILIES.append(entry)
    FAMILIES.sort(key=lambda e: _RANKS[e[1]])
    if unavailable is not None:
        UNAVAILABLE[example] = unavailable
