"""Behaviour policies as plain NumPy: the shipped weights, their file format, inference.

A behaviour policy is a group of per-agent MLP actors (ReLU hidden layers) for one team
of agents, stored as arrays ``layer{j}.weight`` (G, in, out) and ``layer{j}.bias``
(G, 1, out) with G = number of agents (the layout of ``core.networks.AgentMLP``).
Continuous actors squash with tanh into each agent's bounds and add Gaussian exploration
noise of ``noise`` x half the action range, clipped to the bounds; discrete actors sample
from their softmax over legal actions. Inference is NumPy float32 so that rollouts are
cheap per step and reproducible given the seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TeamPolicy:
    """Actors of one team. Shapes: obs (n, O) padded -> actions (n, A) or (n,) int."""

    kind: str  # "continuous" | "discrete"
    weights: list[np.ndarray]
    biases: list[np.ndarray]
    low: np.ndarray | None = None  # (n, A) continuous bounds, 0 in padding
    high: np.ndarray | None = None
    valid: np.ndarray | None = None  # (n, K) bool, discrete: actions each agent has
    noise: float = 0.1

    @property
    def n_agents(self) -> int:
        return self.weights[0].shape[0]

    def _forward(self, obs: np.ndarray) -> np.ndarray:
        """(n, O) -> (n, out), or a batch (B, n, O) -> (B, n, out)."""
        batched = obs.ndim == 3
        x = (
            obs.astype(np.float32).transpose(1, 0, 2)
            if batched  # (n, B, O)
            else obs.astype(np.float32)[:, None, :]
        )  # (n, 1, O)
        for j, (w, b) in enumerate(zip(self.weights, self.biases)):
            if j:
                x = np.maximum(x, 0.0)
            x = np.matmul(x, w) + b
        return x.transpose(1, 0, 2) if batched else x[:, 0, :]

    def mean_action(self, obs: np.ndarray, legal: np.ndarray | None = None) -> np.ndarray:
        """Deterministic action: bounded tanh output, or the most likely legal action."""
        out = self._forward(obs)
        if self.kind == "continuous":  # (single observations only)
            mask = (self.high > self.low).astype(np.float32)
            return ((self.low + 0.5 * (np.tanh(out) + 1.0) * (self.high - self.low)) * mask).astype(
                np.float32
            )
        return np.argmax(self._masked(out, legal), axis=-1).astype(np.int64)

    def _masked(self, logits: np.ndarray, legal: np.ndarray | None) -> np.ndarray:
        ok = self.valid if legal is None else (legal.astype(bool) & self.valid)
        ok = ok | ~ok.any(axis=-1, keepdims=True)
        return np.where(ok, logits, -np.inf)

    def act(
        self,
        obs: np.ndarray,
        legal: np.ndarray | None,
        rng: np.random.Generator,
        noise: float | None = None,
    ) -> np.ndarray:
        """Exploratory action (the behaviour that generates data)."""
        noise = self.noise if noise is None else noise
        if self.kind == "continuous":
            a = self.mean_action(obs)
            half = 0.5 * (self.high - self.low)
            a = a + noise * half * rng.standard_normal(a.shape).astype(np.float32)
            return np.clip(a, self.low, self.high).astype(np.float32)
        logits = self._masked(self._forward(obs), legal)
        z = logits - logits.max(axis=-1, keepdims=True)
        p = np.exp(z)
        p /= p.sum(axis=-1, keepdims=True)
        u = rng.random((*p.shape[:-1], 1))
        return np.minimum((np.cumsum(p, axis=-1) < u).sum(axis=-1), p.shape[-1] - 1).astype(
            np.int64
        )

    def act_batch(
        self, obs: np.ndarray, legal: np.ndarray | None, rng: np.random.Generator
    ) -> np.ndarray:
        """Discrete actions of a batch of teams: obs (B, n, O), legal (B, n, K) -> (B, n),
        the same draws as ``act`` would make team by team."""
        if self.kind != "discrete":
            raise ValueError("act_batch is for discrete teams")
        return self.act(obs, legal, rng)

    # -- storage ------------------------------------------------------------------------
    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        out = {}
        for j, (w, b) in enumerate(zip(self.weights, self.biases)):
            out[f"{prefix}/layer{j}.weight"] = w.astype(np.float32)
            out[f"{prefix}/layer{j}.bias"] = b.astype(np.float32)
        return out

    @classmethod
    def from_arrays(
        cls, arrays, prefix: str, kind: str, low=None, high=None, valid=None, noise: float = 0.1
    ) -> TeamPolicy:
        ws, bs, j = [], [], 0
        while f"{prefix}/layer{j}.weight" in arrays:
            ws.append(np.asarray(arrays[f"{prefix}/layer{j}.weight"], np.float32))
            bs.append(np.asarray(arrays[f"{prefix}/layer{j}.bias"], np.float32))
            j += 1
        if not ws:
            raise KeyError(f"no actor weights under {prefix!r}")
        return cls(kind, ws, bs, low, high, valid, noise)


def per_agent_weights(net) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """An ``AgentMLP``'s weights as n per-agent MLPs, the layout ``TeamPolicy`` runs.

    A shared actor (one MLP with an agent-id one-hot input) becomes the identical
    per-agent function: the one-hot's first-layer rows fold into each agent's first bias
    and the other layers repeat for every agent."""
    ws = [layer.weight.detach().cpu().numpy().copy() for layer in net.layers]
    bs = [layer.bias.detach().cpu().numpy().copy() for layer in net.layers]
    if net.shared:  # (1, O + n, H) -> per agent (n, O, H)
        n = net.n_agents
        w0, b0 = ws[0][0], bs[0][0]  # (O + n, H), (1, H)
        O = w0.shape[0] - n
        bs[0] = np.stack([b0 + w0[O + i][None] for i in range(n)])
        ws[0] = np.repeat(w0[None, :O], n, axis=0)
        ws[1:] = [np.repeat(w, n, axis=0) for w in ws[1:]]
        bs[1:] = [np.repeat(b, n, axis=0) for b in bs[1:]]
    return ws, bs
