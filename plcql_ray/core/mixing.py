"""MAICQ's factorised critic (``core.baselines.MAICQ``): per-agent utilities over the
actions and QMIX's monotonic mixer, with their target copy."""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from plcql_ray.core.layers import MLP, InputNorm
from plcql_ray.core.spec import AgentSpec


class AgentUtilities(nn.Module):
    """MAICQ's per-agent utilities Q_i(s, o_i, .) over the K actions: one MLP shared by
    the agents with an agent-id one-hot in its input (ReLU hidden units), its output a
    state value plus per-action advantages, as the ICQ code's critic. (B, S), (B, n, O)
    normalised -> (B, n, K)."""

    def __init__(
        self, state_dim: int, obs_dim: int, n_agents: int, hidden: tuple[int, ...], K: int
    ):
        super().__init__()
        self.body = MLP(state_dim + obs_dim + n_agents, hidden[:-1], hidden[-1], nn.ReLU)
        self.value = nn.Linear(hidden[-1], 1)
        self.advantage = nn.Linear(hidden[-1], K)

    def forward(self, s: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        B, n, _ = obs.shape
        ids = torch.eye(n, device=obs.device, dtype=obs.dtype).expand(B, n, n)
        x = torch.cat([s[:, None].expand(B, n, s.shape[-1]), obs, ids], dim=-1)
        h = F.relu(self.body(x))
        return self.value(h) + self.advantage(h)


class QMixer(nn.Module):
    """QMIX's monotonic mixer: Q_tot = ELU(q W1(s) + b1(s)) w2(s) + V(s), W1 = |hyper_1(s)|
    (n, D), w2 = |hyper_2(s)| (D,), one linear layer per hypernetwork; ``k(s)`` the
    agents' normalised first-order weights (W1 w2 / sum_i (W1 w2)_i), MAICQ's
    per-agent coefficient."""

    def __init__(self, state_dim: int, n_agents: int, embed: int):
        super().__init__()
        self.n_agents, self.embed = n_agents, embed
        self.hyper_w1 = nn.Linear(state_dim, embed * n_agents)
        self.hyper_w2 = nn.Linear(state_dim, embed)
        self.hyper_b1 = nn.Linear(state_dim, embed)
        self.value = MLP(state_dim, (embed,), 1, nn.ReLU)

    def _weights(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w1 = self.hyper_w1(s).abs().view(-1, self.n_agents, self.embed)  # (B, n, D)
        return w1, self.hyper_w2(s).abs()  # (B, D)

    def forward(self, q: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """q (B, n) the agents' utilities at their actions, s (B, S) -> Q_tot (B,)."""
        w1, w2 = self._weights(s)
        hidden = F.elu(torch.einsum("bn,bnd->bd", q, w1) + self.hyper_b1(s))
        return (hidden * w2).sum(-1) + self.value(s)[:, 0]

    def k(self, s: torch.Tensor) -> torch.Tensor:
        """(B, S) -> (B, n), non-negative, summing to 1 over the agents."""
        w1, w2 = self._weights(s)
        k = torch.einsum("bnd,bd->bn", w1, w2)
        return k / k.sum(-1, keepdim=True)


class FactorisedCritic(nn.Module):
    """MAICQ's critic (``core.baselines.MAICQ``): per-agent utilities and a QMIX mixer
    (``online``, which the ``method`` optimiser trains) and their target copy
    (``target``); state and observation inputs normalised with the dataset's statistics,
    shared by both."""

    def __init__(self, spec: AgentSpec, hidden: tuple[int, ...], embed: int):
        super().__init__()
        self.state_norm = InputNorm(spec.state_dim)
        self.obs_norm = InputNorm(spec.n_agents, spec.obs_dim)
        K = spec.n_actions_max
        self.online = nn.ModuleDict(
            {
                "utilities": AgentUtilities(
                    spec.state_dim, spec.obs_dim, spec.n_agents, tuple(hidden), K
                ),
                "mixer": QMixer(spec.state_dim, spec.n_agents, embed),
            }
        )
        self.target = copy.deepcopy(self.online).requires_grad_(False)

    def set_input_stats(self, stats: Mapping[str, Any]) -> None:
        self.state_norm.set(stats["state_mean"], stats["state_std"])
        self.obs_norm.set(stats["obs_mean"], stats["obs_std"])

    def utilities(self, s: torch.Tensor, obs: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Q_i(s, o_i, .) for every action: (B, S), (B, n, O) -> (B, n, K)."""
        nets = self.target if target else self.online
        return nets["utilities"](self.state_norm(s), self.obs_norm(obs))

    def mix(self, q: torch.Tensor, s: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Q_tot from the agents' utilities at their actions: (B, n), (B, S) -> (B,)."""
        return (self.target if target else self.online)["mixer"](q, self.state_norm(s))

    def k(self, s: torch.Tensor) -> torch.Tensor:
        """The online mixer's per-agent coefficients (B, n)."""
        return self.online["mixer"].k(self.state_norm(s))

    def q_tot(
        self, s: torch.Tensor, obs: torch.Tensor, actions: torch.Tensor, target: bool = False
    ) -> torch.Tensor:
        """Q_tot(s, a) at integer joint actions (B, n) -> (B,)."""
        q = self.utilities(s, obs, target).gather(-1, actions[..., None])[..., 0]
        return self.mix(q, s, target)
