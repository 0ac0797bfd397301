"""Layers the networks share (``core.networks``, ``core.mixing``): fixed input
normalisation from the dataset's statistics, and a plain MLP."""

from __future__ import annotations

import torch
from torch import nn


class InputNorm(nn.Module):
    """Fixed affine input normalisation ``(x - mean) * inv_std`` from dataset statistics.

    Plays the role of CFCQL's input BatchNorm without batch-dependent statistics: the
    buffers are set once from the whole dataset (``PLCQLNetworks.set_input_stats``) and
    travel with the networks' state (checkpoints, the RLModule, evaluation workers).
    Identity until set. ``shape`` is the input's trailing shape.
    """

    def __init__(self, *shape: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(*shape))
        self.register_buffer("inv_std", torch.ones(*shape))

    def set(self, mean: torch.Tensor, std: torch.Tensor, eps: float = 1e-2) -> None:
        """Inputs whose std is at most ``eps`` (constant or padded) are centred, not scaled:
        dividing by a near-zero std would blow up whatever the environment later shows."""
        with torch.no_grad():
            self.mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
            std = torch.as_tensor(std, dtype=torch.float32)
            self.inv_std.copy_(
                torch.where(std > eps, 1.0 / std.clamp_min(eps), torch.ones_like(std))
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) * self.inv_std


class MLP(nn.Module):
    """Plain MLP, tanh hidden units by default (the PAR policy and its value baseline;
    the coverage model's networks use ReLU)."""

    def __init__(
        self,
        in_dim: int,
        hidden: tuple[int, ...],
        out_dim: int,
        activation: type[nn.Module] = nn.Tanh,
    ):
        super().__init__()
        dims = [in_dim, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), activation()]
        layers.append(nn.Linear(dims[-1], out_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)
