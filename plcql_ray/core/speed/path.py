"""The fast path: the update's costly functions, computed as ``core.algorithm``'s plain path
computes them (the same math and the same random draws) but faster.

- the critic's gradient: the TD loss and the counterfactual penalty read one critic state
  block per transition, and the penalty runs forward and backward in cache-sized chunks,
  in bf16 and compiled where the speed settings choose so (``speed.choice``);
- SPaCQL's target: the state block once per next state for all n subsets;
- the PAR policy's PPO epochs with their gradients in closed form (``speed.ppo``).

``PLCQLUpdater`` uses it unless ``implementation: plain``.
"""

from __future__ import annotations

import dataclasses

import torch

from plcql_ray.core import losses
from plcql_ray.core.algorithm import CriticGrad, Learner, bootstrap_rows
from plcql_ray.core.batch import Batch
from plcql_ray.core.speed import choice as speed_choice
from plcql_ray.core.speed.penalty import CounterfactualPenalty
from plcql_ray.core.speed.ppo import par_ppo_update


class FastPath:
    """The speed-critical functions for one updater (its networks, generator, settings)."""

    name = "fast"

    def __init__(self, up: Learner):
        self.up = up
        if up.device.type == "cpu":
            speed_choice.retain_freed_memory()  # no page faults for each update's activations
        self.penalty = CounterfactualPenalty(
            up.cfg, up.spec, up.nets, up.device, up.gen, up.cf_weights
        )

    # ---- speed settings ------------------------------------------------------------------
    @property
    def precision(self) -> str:
        """The precision the penalty runs in ("auto" resolved by ``prepare``)."""
        speed = self.up.speed
        p = speed.penalty_precision if speed is not None else self.up.cfg.penalty_precision
        return "float32" if p == "auto" else p

    @property
    def compiled(self) -> bool:
        speed = self.up.speed
        return (speed.compile if speed is not None else self.up.cfg.compile) is True

    def prepare(
        self, batch_size: int, hardware: speed_choice.Hardware | None = None
    ) -> speed_choice.SpeedChoice:
        """Resolve ``penalty_precision``/``compile`` ("auto": probe the hardware, then time a
        few penalty chunks of this batch size in each candidate setting, about a second or
        two, plus compilation where compiled is tried). Compiles here, not in the first
        update, so update rates exclude compilation. Never touches the training RNG."""
        cfg = self.up.cfg
        hw = hardware or speed_choice.probe_hardware(self.up.device)
        if not cfg.method.penalty:  # nothing to tune: the penalty is what is measured
            return speed_choice.choose("float32", False, hw, None)

        def measure(precision: str, compiled: bool) -> float:
            return self.penalty.measure(batch_size, precision, compiled)

        return speed_choice.choose(
            cfg.penalty_precision,
            cfg.compile,
            hw,
            measure,
            compile_seconds=lambda: self.penalty.compile_s,
        )

    def prepare_compiled(self, batch_size: int) -> None:
        """Compile the penalty now (not in the first update) where it is to run compiled."""
        if self.compiled and not self.penalty.has(self.precision, True):
            self.penalty.measure(batch_size, self.precision, True, reps=1)
        speed = self.up.speed
        if self.penalty.compile_s and speed is not None:
            self.up.speed = dataclasses.replace(
                speed, measured={**speed.measured, "compile_s": self.penalty.compile_s}
            )

    # ---- the functions the update calls ---------------------------------------------------
    def critic_backward(self, b: Batch, a_enc: torch.Tensor, y: torch.Tensor) -> CriticGrad:
        """The critic loss's gradient: TD and the dataset-action half of the penalty in one
        backward, then the counterfactual half chunk by chunk; both read one leaf copy of
        the state block, whose gradient goes through the block once at the end."""
        up, cfg = self.up, self.up.cfg
        stats, hs, hs_leaf = self.penalty.state_block(b, a_enc)
        q = up.nets.critic(b.state, a_enc, stats=stats, hs=hs_leaf)  # (E, B)
        td = losses.critic_td_loss(q, y, bootstrap_rows(up, q))
        q_data = cfg.effective_alpha * up.cf_weights.sum() * q.mean(dim=1).sum()
        (td - q_data).backward()
        cf = self.penalty.backward(b, a_enc, self.precision, self.compiled, None, hs_leaf)
        hs.backward(hs_leaf.grad)
        return CriticGrad(q.detach(), td.detach(), cfg.effective_alpha * cf - q_data.detach())

    def every_k_target_q(self, s_next: torch.Tensor, a_next_all: torch.Tensor) -> torch.Tensor:
        """Target Q of the n joint actions per next state: (n, B, n, A) -> (n, E, B)."""
        return self.up.nets.critic_target.forward_actions(s_next, a_next_all).transpose(0, 1)

    def par_step(self, context, k, logp_old, r_par, valid, order, step):
        """PPO epochs on the PAR policy (``speed.ppo.par_ppo_update``)."""
        up = self.up
        return par_ppo_update(
            up.nets.par,
            up.modules.par_opt,
            context,
            k,
            logp_old,
            r_par,
            valid,
            up.cfg,
            step=step,
            order=order,
        )
