"""Shapes and bounds the core needs about a task (built from a dataset card)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


class AgentSizes:
    """Derived sizes of anything that lists its agents' ``agent_ids``, ``obs_sizes``,
    ``action_sizes`` and (discrete) ``num_actions``: a task's spec and a dataset card."""

    agent_ids: tuple[str, ...] | list[str]
    obs_sizes: tuple[int, ...] | list[int]
    action_sizes: tuple[int, ...] | list[int]
    num_actions: tuple[int, ...] | list[int] | None

    @property
    def n_agents(self) -> int:
        return len(self.agent_ids)

    @property
    def obs_max(self) -> int:
        """Width of the padded observation column."""
        return max(self.obs_sizes)

    @property
    def act_max(self) -> int:
        """Width of the padded action column (1 for discrete tasks)."""
        return max(self.action_sizes)

    @property
    def num_actions_max(self) -> int:
        return max(self.num_actions) if self.num_actions else 0


@dataclass(frozen=True)
class AgentSpec:
    """Sizes of one multi-agent problem, padded to the largest agent.

    ``low``/``high``: (n, A) action bounds (zeros in padding); ``act_mask``: (n, A) 1 on
    true action dims; ``num_actions``: (n,) for discrete tasks.
    """

    n_agents: int
    state_dim: int
    obs_dim: int  # padded obs width
    discrete: bool
    act_dim: int = 0  # continuous: padded action width
    low: tuple[tuple[float, ...], ...] = ()
    high: tuple[tuple[float, ...], ...] = ()
    act_sizes: tuple[int, ...] = ()
    num_actions: tuple[int, ...] = ()  # discrete: actions per agent

    @property
    def n_actions_max(self) -> int:
        return max(self.num_actions) if self.num_actions else 0

    @property
    def critic_action_dim(self) -> int:
        """Width of one agent's action as the critic sees it (one-hot for discrete)."""
        return self.n_actions_max if self.discrete else self.act_dim

    def bounds(self, device=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(low, high, mask), each (n, A) float32."""
        low = torch.tensor(self.low, dtype=torch.float32, device=device)
        high = torch.tensor(self.high, dtype=torch.float32, device=device)
        mask = torch.zeros_like(low)
        for i, s in enumerate(self.act_sizes):
            mask[i, :s] = 1.0
        return low, high, mask

    @classmethod
    def from_card(cls, card) -> AgentSpec:
        """From a ``DatasetCard`` (or anything with the same fields)."""
        n = len(card.agent_ids)
        if card.action_kind == "discrete":
            return cls(
                n, card.state_size, max(card.obs_sizes), True, num_actions=tuple(card.num_actions)
            )
        A = max(card.action_sizes)
        low = [list(x) + [0.0] * (A - len(x)) for x in card.action_low]
        high = [list(x) + [0.0] * (A - len(x)) for x in card.action_high]
        return cls(
            n,
            card.state_size,
            max(card.obs_sizes),
            False,
            A,
            tuple(map(tuple, low)),
            tuple(map(tuple, high)),
            tuple(card.action_sizes),
        )

    @classmethod
    def continuous(
        cls,
        n: int,
        state_dim: int,
        obs_dim: int,
        act_dim: int,
        low: float = -1.0,
        high: float = 1.0,
    ) -> AgentSpec:
        """Homogeneous continuous agents (tests and benchmarks)."""
        return cls(
            n,
            state_dim,
            obs_dim,
            False,
            act_dim,
            ((low,) * act_dim,) * n,
            ((high,) * act_dim,) * n,
            (act_dim,) * n,
        )

    @classmethod
    def discrete_agents(cls, n: int, state_dim: int, obs_dim: int, num_actions: int) -> AgentSpec:
        return cls(n, state_dim, obs_dim, True, num_actions=(num_actions,) * n)


def normalised_score(
    episode_return: float, random: float | None, expert: float | None
) -> float | None:
    """100 (R - R_random) / (R_expert - R_random): 0 is the uniform-random policy, 100
    the expert behaviour policy; None without both references (or with equal ones)."""
    if random is None or expert is None or expert == random:
        return None
    return 100.0 * (episode_return - random) / (expert - random)
