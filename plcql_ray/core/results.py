"""What one update reports: small frozen results per phase, built by keyword, and the
update's ``UpdateResult`` over them. Every value is a device tensor (no host sync)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch


@dataclass(frozen=True)
class CriticPhase:
    """Critic step: every value a 0-dim tensor on the learner's device."""

    td: torch.Tensor  # sum_j mean_b (Q_j - Y)^2
    penalty: torch.Tensor  # xi_c (alpha included)
    q_mean: torch.Tensor  # Q_j(s, a) over members and batch
    q_min: torch.Tensor
    q_max: torch.Tensor
    target_mean: torch.Tensor  # mean Y
    grad_norm: torch.Tensor  # critic gradient norm before clipping
    used: bool = True  # False for behaviour cloning (no critic): every value NaN


@dataclass(frozen=True)
class ActorPhase:
    updated: bool  # whether this update had an actor step (one per policy_delay)
    loss: torch.Tensor  # NaN on updates without an actor step
    grad_norm: torch.Tensor  # max over agents of the actor gradient norm before clipping
    # fraction of the actors' action components within 1% of the range from a bound on
    # the batch (losses.action_saturation); NaN without an actor step and on discrete tasks
    saturation: torch.Tensor


@dataclass(frozen=True)
class ParPhase:
    """Bandit reward and PAR policy; the PPO values are NaN without a PAR policy."""

    policy_loss: torch.Tensor  # PPO clipped surrogate (last epoch)
    value_loss: torch.Tensor
    entropy: torch.Tensor  # mean entropy of pi_par(. | s')
    clip_frac: torch.Tensor
    expected_k: torch.Tensor  # mean over the batch of E[k | s'] (fixed-k: the k used)
    u_q: torch.Tensor  # mean std_j Q_j(s', a'(k)) over the online ensemble
    r_par: torch.Tensor  # mean bandit reward
    w: torch.Tensor  # mean uncertainty weight
    used: bool = False  # whether a PAR policy was trained (its PPO values are defined)
    novelty: torch.Tensor | None = None  # coverage-priced: mean relative novelty of a'(k)


@dataclass(frozen=True)
class TargetPhase:
    mean_k: torch.Tensor  # mean replaced agents per transition
    k_hist: torch.Tensor  # (n,) fraction of transitions with k = 1..n
    evals_per_transition: int  # target-ensemble evaluations per transition
    # SPaCQL only: mean target-ensemble uncertainty u_k per k, (n,); its k_hist holds the
    # mean weights w_k and mean_k the weighted mean of k
    u_per_k: torch.Tensor | None = None


class NonFiniteError(FloatingPointError):
    """A loss, gradient norm or parameter became NaN or infinite."""

    def __init__(self, update: int, quantities: list[str]):
        self.update, self.quantities = update, quantities
        super().__init__(f"non-finite {', '.join(quantities)} at update {update}")


# what must be finite wherever it is defined (the others may be NaN by design: the actor
# loss of updates without an actor step, the PAR losses of variants without a PAR policy)
CHECKED = (
    "losses/critic_td",
    "losses/penalty",
    "grad/critic_norm",
    "losses/actor",
    "grad/actor_norm_max",
    "par/policy_loss",
    "par/value_loss",
)


@dataclass(frozen=True)
class UpdateResult:
    """Everything one update logs (docs/algorithm.md), as device tensors:
    nothing here forces a host sync. ``metrics()`` reads them (one sync); the learner
    instead accumulates ``metric_vector()`` on the device over a whole iteration."""

    update: int  # index of this update (0-based)
    critic: CriticPhase
    actor: ActorPhase
    par: ParPhase
    target: TargetPhase

    def metric_names(self) -> list[str]:
        names = [
            "losses/critic_td",
            "losses/penalty",
            "losses/critic",
            "losses/actor",
            "q/mean",
            "q/min",
            "q/max",
            "q/target_mean",
            "grad/critic_norm",
            "grad/actor_norm_max",
            "par/policy_loss",
            "par/value_loss",
            "par/entropy",
            "par/clip_frac",
            "par/mean_k",
            "par/expected_k",
            "par/u_q",
            "par/r_par",
            "par/w",
            "actor/saturation",
        ]
        n = self.target.k_hist.shape[0]
        names += [f"par/k_frac_{i + 1}" for i in range(n)]
        if self.target.u_per_k is not None:
            names += [f"spacql/u_k{i + 1}" for i in range(n)]
        if self.par.novelty is not None:
            names.append("par/novelty")
        return names

    def metric_vector(self) -> torch.Tensor:
        """All metrics as one float tensor on the device, in ``metric_names()`` order."""
        c, a, p, t = self.critic, self.actor, self.par, self.target
        scalars = torch.stack(
            [
                c.td,
                c.penalty,
                c.td + c.penalty,
                a.loss,
                c.q_mean,
                c.q_min,
                c.q_max,
                c.target_mean,
                c.grad_norm,
                a.grad_norm,
                p.policy_loss,
                p.value_loss,
                p.entropy,
                p.clip_frac,
                t.mean_k,
                p.expected_k,
                p.u_q,
                p.r_par,
                p.w,
                a.saturation,
            ]
        ).float()
        parts = [scalars, t.k_hist.float()]
        if t.u_per_k is not None:
            parts.append(t.u_per_k.float())
        if p.novelty is not None:
            parts.append(p.novelty.float().reshape(1))
        return torch.cat(parts)

    def checked_vector(self) -> torch.Tensor:
        """``CHECKED`` as one device tensor; undefined entries are 0 (finite)."""
        c, a, p = self.critic, self.actor, self.par
        zero = torch.zeros((), device=c.td.device)
        critic = (c.td, c.penalty, c.grad_norm) if c.used else (zero, zero, zero)
        return torch.stack(
            [
                *critic,
                a.loss if a.updated else zero,
                a.grad_norm if a.updated else zero,
                p.policy_loss if p.used else zero,
                p.value_loss if p.used else zero,
            ]
        ).float()

    def metrics(self) -> dict[str, float]:
        """Flat metrics with stable prefixes (losses/, q/, grad/, actor/, par/, spacql/,
        perf/)."""
        d = dict(zip(self.metric_names(), self.metric_vector().tolist()))
        d["perf/target_evals_per_transition"] = float(self.target.evals_per_transition)
        return d

    # host views (each one syncs; for tests and interactive use): name -> device value
    _HOST = {
        "critic_td": lambda r: r.critic.td,
        "penalty": lambda r: r.critic.penalty,
        "critic_loss": lambda r: r.critic.td + r.critic.penalty,
        "actor_loss": lambda r: r.actor.loss,
        "par_policy_loss": lambda r: r.par.policy_loss,
        "expected_k": lambda r: r.par.expected_k,
    }

    def __getattr__(self, name: str) -> float:
        if name in self._HOST:
            return float(self._HOST[name](self))
        raise AttributeError(name)

    @property
    def actor_updated(self) -> bool:
        return self.actor.updated

    @property
    def k_hist(self) -> tuple[float, ...]:
        return tuple(self.target.k_hist.tolist())

    @property
    def target_evals_per_transition(self) -> int:
        return self.target.evals_per_transition


@dataclass(frozen=True)
class SpeedChoice:
    """The resolved speed settings of one learner, why, and what was measured."""

    penalty_precision: str  # "float32" or "bfloat16"
    compile: bool
    reason: str  # one line: why this precision and why (not) compiled
    hardware: dict[str, Any] = field(default_factory=dict)
    # microseconds of penalty forward+backward per transition, per setting measured,
    # plus "compile_s" (seconds the first compiled call took) where compiled
    measured: dict[str, float] = field(default_factory=dict)
    requested: dict[str, Any] = field(default_factory=dict)  # what the config asked for
    warnings: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["warnings"] = list(self.warnings)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SpeedChoice:
        d = dict(d)
        d["warnings"] = tuple(d.get("warnings", ()))
        return cls(**d)

    def summary(self) -> str:
        times = ", ".join(f"{k} {v:.3g}" for k, v in self.measured.items())
        return (
            f"speed: penalty {self.penalty_precision}, "
            f"{'compiled' if self.compile else 'eager'} ({self.reason})"
            + (f"; measured [us/transition] {times}" if times else "")
        )
