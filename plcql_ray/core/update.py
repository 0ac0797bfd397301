"""The learner's state around one PLCQL update: networks, optimisers, the training RNG,
counters, the speed path and checkpoints. The update itself is ``core.algorithm.update``
(Algorithm 1); the methods compared are ``core.variants``.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from plcql_ray.core import algorithm
from plcql_ray.core.batch import Batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import PLCQLNetworks
from plcql_ray.core.penalty import Bounds
from plcql_ray.core.results import SpeedChoice, UpdateResult
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.steps import ActorObjective, clip_grad_norm_per_group
from plcql_ray.core.variants import ParTarget

if TYPE_CHECKING:
    from plcql_ray.core.speed import Hardware

GradHook = Callable[[list[nn.Parameter]], None]


def optimizer_groups(nets: PLCQLNetworks, cfg: CoreConfig) -> list[tuple[str, nn.Module, float]]:
    """(name, module, learning rate) of each network group with an optimiser of its own:
    critic ensemble, actors, PAR policy + value, and the coverage model's predictor where
    the reward uses one. The RLlib learner registers its optimisers under these names."""
    groups = [
        ("critic", nets.critic, cfg.critic_lr),
        ("actor", nets.actor, cfg.actor_lr),
        ("par", nets.par, cfg.par_lr),
    ]
    if nets.coverage is not None:
        groups.append(("coverage", nets.coverage.predictor, cfg.critic_lr))
    if nets.method_nets is not None:  # a method's own networks (MAICQ's factorised critic)
        groups.append(("method", nets.method_nets.online, cfg.critic_lr))
    return groups


def make_optimizers(nets: PLCQLNetworks, cfg: CoreConfig) -> tuple[torch.optim.Optimizer, ...]:
    """One ``adam`` per ``optimizer_groups`` entry, in that order."""
    return tuple(adam(m.parameters(), lr) for _, m, lr in optimizer_groups(nets, cfg))


def adam(params: Iterable[nn.Parameter], lr: float) -> torch.optim.Optimizer:
    """Adam with torch's fused kernel (one kernel per parameter for the whole step, faster
    than the multi-tensor ``foreach`` form on these small networks: docs/performance.md),
    where the parameters' device has one; ``foreach`` elsewhere."""
    params = list(params)
    fused = all(p.device.type in ("cpu", "cuda") for p in params)
    return torch.optim.Adam(params, lr=lr, fused=fused, foreach=None if fused else True)


class PLCQLUpdater:
    """Owns networks, optimisers, RNG and counters; ``update(batch)`` runs one step.

    ``grad_hook(params)`` is called after each backward pass and before the optimiser
    step: data-parallel learners pass an all-reduce there (core stays Ray-free).
    """

    def __init__(
        self,
        cfg: CoreConfig,
        spec: AgentSpec,
        device: torch.device | str = "cpu",
        seed: int = 0,
        grad_hook: GradHook | None = None,
        nets: PLCQLNetworks | None = None,
        optimizers: tuple[torch.optim.Optimizer, ...] | None = None,
    ):
        """``nets``/``optimizers`` (critic, actor, par) may come from outside, e.g. an
        RLlib RLModule and the optimizers its Learner registered."""
        self.cfg = cfg.validate(spec.n_agents, spec.discrete)
        # the TD target's reward scale (None: unscaled; PLCQLConfig fills in the task's)
        self.reward_scale = 1.0 if cfg.reward_scale is None else float(cfg.reward_scale)
        self.spec = spec
        self.device = torch.device(device)
        if nets is None:
            torch.manual_seed(seed)  # parameter initialisation
            nets = PLCQLNetworks(spec, cfg)
        nets = nets.to(self.device)
        if optimizers is None:
            optimizers = make_optimizers(nets, cfg)
        # one optimiser per ``optimizer_groups`` entry, in its order
        opts = dict(zip((name for name, _, _ in optimizer_groups(nets, cfg)), optimizers))
        self.modules = algorithm.Modules(
            nets,
            opts["critic"],
            opts["actor"],
            opts["par"],
            opts.get("coverage"),
            opts.get("method"),
        )
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(seed)
        self.grad_hook = grad_hook
        # resolved speed settings (``prepare``); explicit settings resolve without measuring
        self.speed: SpeedChoice | None = None
        self.num_updates = 0
        n = spec.n_agents
        w = torch.full((n,), 1.0 / n) if cfg.cf_weights is None else torch.tensor(cfg.cf_weights)
        self.cf_weights = w.to(self.device, torch.float32)
        self.box = None
        if not spec.discrete:
            self.box = Bounds(*(x.to(self.device) for x in spec.bounds()))
            self.low, self.high, self.act_mask = self.box
        self.actor_objective = ActorObjective(cfg, spec, self.nets, self.device, self.gen)
        # Algorithm 1 as stated, no speed package; also for a method with a critic loss of
        # its own (the speed package implements the counterfactual penalty's)
        if cfg.implementation == "plain" or not cfg.method.fast_path:
            self.path = algorithm.PlainPath(self)
        else:
            from plcql_ray.core.speed import FastPath

            self.path = FastPath(self)

    # the modules by name (``self.modules`` holds them)
    @property
    def nets(self) -> PLCQLNetworks:
        return self.modules.nets

    @property
    def critic_opt(self) -> torch.optim.Optimizer:
        return self.modules.critic_opt

    @property
    def actor_opt(self) -> torch.optim.Optimizer:
        return self.modules.actor_opt

    @property
    def par_opt(self) -> torch.optim.Optimizer:
        return self.modules.par_opt

    @property
    def coverage_opt(self) -> torch.optim.Optimizer | None:
        return self.modules.coverage_opt

    @property
    def method_opt(self) -> torch.optim.Optimizer | None:
        return self.modules.method_opt

    def update(self, b: Batch) -> UpdateResult:
        """One update of Algorithm 1 (``core.algorithm.update``)."""
        if self.speed is None:
            self.prepare(b.size)
        return algorithm.update(self, b)

    def par_target(self, b: Batch) -> ParTarget:
        """Step 1 alone: k, the replaced subset, a'(k) and Y (draws from the training RNG)."""
        return self.cfg.method.target(self, b)

    def apply_gradients(self, group: str) -> torch.Tensor:
        """All-reduce (data-parallel learners), clip, step the optimiser of ``group``
        (``optimizer_groups``). Clipping comes after the all-reduce, so every learner
        applies the same step. Returns the gradient norm before clipping (a device
        tensor; the largest agent's for the actors)."""
        opt, module = {
            "critic": (self.critic_opt, self.nets.critic),
            "actor": (self.actor_opt, self.nets.actor),
            "par": (self.par_opt, self.nets.par),
            "coverage": (self.coverage_opt, getattr(self.nets.coverage, "predictor", None)),
            "method": (self.method_opt, getattr(self.nets.method_nets, "online", None)),
        }[group]
        params = list(module.parameters())
        if self.grad_hook is not None:
            self.grad_hook(params)
        max_norm = self.cfg.max_grad_norm
        if group == "method":  # a method's own critic: its whole norm at max_grad_norm
            limit = float("inf") if max_norm is None else max_norm
            norm = nn.utils.clip_grad_norm_(params, limit, foreach=True)
        elif group == "critic":
            # CFCQL clips its twin critic's norm at max_grad_norm; the E-member ensemble
            # gets the same budget per pair of members (sqrt(E/2) x max_grad_norm)
            limit = float("inf") if max_norm is None else max_norm * (self.cfg.ensemble / 2) ** 0.5
            norm = nn.utils.clip_grad_norm_(params, limit, foreach=True)
        elif group == "actor":
            norm = clip_grad_norm_per_group(params, max_norm)  # each agent's actor (CFCQL)
        else:  # the PAR policy and its value baseline (PPO's step), the coverage model:
            # unclipped
            norm = torch.zeros((), device=self.device)
        opt.step()
        return norm.detach()

    # ---- speed settings ------------------------------------------------------------------
    def prepare(self, batch_size: int, hardware: Hardware | None = None) -> SpeedChoice:
        """Resolve the speed settings for this batch size (``FastPath.prepare``; the plain
        path runs in float32, eager)."""
        if isinstance(self.path, algorithm.PlainPath):
            self.speed = SpeedChoice(
                "float32",
                False,
                "the plain path: float32, eager",
                requested={"implementation": "plain"},
            )
        else:
            self.speed = self.path.prepare(batch_size, hardware)
            self.path.prepare_compiled(batch_size)
        return self.speed

    def prepare_compiled(self, batch_size: int) -> None:
        """Compile the penalty now (not in the first update) where it is to run compiled."""
        if not isinstance(self.path, algorithm.PlainPath):
            self.path.prepare_compiled(batch_size)

    def set_speed(self, choice: SpeedChoice | dict[str, Any]) -> None:
        """Adopt settings resolved elsewhere (a checkpoint, or rank 0 of several learners),
        so a resumed run or every data-parallel learner computes with the same numerics."""
        self.speed = choice if isinstance(choice, SpeedChoice) else SpeedChoice.from_dict(choice)

    # ---- checkpointing -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Networks, targets, optimisers, RNG stream and counters (a copy, never aliased)."""
        return copy.deepcopy(
            {
                "nets": self.nets.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
                "actor_opt": self.actor_opt.state_dict(),
                "par_opt": self.par_opt.state_dict(),
                **(
                    {}
                    if self.coverage_opt is None
                    else {"coverage_opt": self.coverage_opt.state_dict()}
                ),
                **({} if self.method_opt is None else {"method_opt": self.method_opt.state_dict()}),
                "rng": self.gen.get_state(),
                "num_updates": self.num_updates,
                "config": self.cfg.to_dict(),
                "speed": self.speed.to_dict() if self.speed is not None else None,
            }
        )

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.nets.load_state_dict(state["nets"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.par_opt.load_state_dict(state["par_opt"])
        if self.coverage_opt is not None:
            self.coverage_opt.load_state_dict(state["coverage_opt"])
        if self.method_opt is not None:
            self.method_opt.load_state_dict(state["method_opt"])
        self.gen.set_state(state["rng"].cpu() if hasattr(state["rng"], "cpu") else state["rng"])
        self.num_updates = int(state["num_updates"])
        if state.get("speed") and "auto" in (self.cfg.penalty_precision, self.cfg.compile):
            self.restore_speed(state["speed"])

    def restore_speed(self, stored: dict[str, Any]) -> None:
        """On resume: keep what "auto" chose before (same numerics as the interrupted run);
        settings the config gives explicitly win over the stored ones."""
        choice = SpeedChoice.from_dict(stored)
        if self.cfg.penalty_precision != "auto":
            choice = dataclasses.replace(choice, penalty_precision=self.cfg.penalty_precision)
        if self.cfg.compile != "auto":
            choice = dataclasses.replace(choice, compile=bool(self.cfg.compile))
        self.set_speed(choice)

    def parameters(self) -> Iterable[nn.Parameter]:
        return self.nets.parameters()
