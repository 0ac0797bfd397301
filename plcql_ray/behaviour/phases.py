"""What a behaviour trainer's phase returns (TD3's and PPO's alike): the snapshots it
kept with their evaluated returns, and the learning curve."""

from __future__ import annotations

from dataclasses import dataclass, field

from plcql_ray.behaviour.policy import TeamPolicy


@dataclass
class Snapshot:
    step: int
    eval_return: float
    policy: TeamPolicy = field(repr=False)


@dataclass
class PhaseResult:
    snapshots: list[Snapshot]
    start_steps: int
    steps: int
    curve: list[tuple[int, float]]
    opponent: TeamPolicy | None = None
    wall_s: float = 0.0
    win_curve: list[tuple[int, float]] | None = None  # tasks with a win flag (SMAX)
