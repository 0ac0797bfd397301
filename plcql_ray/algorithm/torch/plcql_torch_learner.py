"""PLCQL Learner: calls ``core.update`` and logs what it returns; no math of its own.

Data: each learner receives its own split of the Ray Data stream once (``load_data``)
and keeps it on its device; every update samples a minibatch from it with the
learner's generator, which is part of the checkpoint, so a restored run continues the
exact same stream of minibatches. Gradients of data-parallel learners are averaged
with ``torch.distributed`` (gloo on CPU, NCCL on GPU) inside core's ``grad_hook``,
after every backward pass, for the critic, the actors and the PAR policy alike.
"""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.learner.torch.torch_learner import TorchLearner

from plcql_ray.algorithm import plcql_learner as keys
from plcql_ray.core.buffer import DeviceBuffer, MetricSums
from plcql_ray.core.update import PLCQLUpdater, adam, optimizer_groups
from plcql_ray.data.prelearn import moment_sums

CORE_STATE = "plcql_core"


class PLCQLTorchLearner(TorchLearner):
    def build(self) -> None:
        super().build()
        module = self.module[DEFAULT_MODULE_ID]
        distributed = dist.is_available() and dist.is_initialized()
        self._rank = dist.get_rank() if distributed else 0
        self._world = dist.get_world_size() if distributed else 1
        if self.config.num_learners > 0 and self._device.type == "cpu":
            # a remote CPU learner gets its own CPU share; more threads only oversubscribe
            cpus = self.config.num_cpus_per_learner
            torch.set_num_threads(max(1, int(cpus)) if isinstance(cpus, int | float) else 1)
        if self._world > 1:  # identical start on every learner
            for p in module.nets.state_dict().values():
                dist.broadcast(p.data if hasattr(p, "data") else p, src=0)
        seed = int(self.config.seed or 0)
        self._updater = PLCQLUpdater(
            module.core_config,
            module.agent_spec,
            device=self._device,
            seed=seed + 7919 * self._rank,
            grad_hook=self._allreduce_grads if self._world > 1 else None,
            nets=module.nets,
            optimizers=tuple(
                self.get_optimizer(DEFAULT_MODULE_ID, name)
                for name, _, _ in optimizer_groups(module.nets, module.core_config)
            ),
        )
        self._buffer: DeviceBuffer | None = None
        # speed settings ("auto": probe + a short measurement, compiling where tried) are
        # resolved here, before training, so update rates exclude compilation; with several
        # learners rank 0's choice is adopted by all, so every learner computes alike
        t0 = time.perf_counter()
        self._updater.prepare(int(self.config.train_batch_size_per_learner))
        if self._world > 1:
            choice = [self._updater.speed.to_dict() if self._rank == 0 else None]
            dist.broadcast_object_list(choice, src=0)
            if self._rank > 0:
                self._updater.set_speed(choice[0])
                self._updater.prepare_compiled(int(self.config.train_batch_size_per_learner))
        self._speed_setup_s = time.perf_counter() - t0

    # ---- optimisers: one per network group, registered so RLlib checkpoints them ----
    def configure_optimizers_for_module(self, module_id, config=None) -> None:
        module = self._module[module_id]
        for name, net, lr in optimizer_groups(module.nets, module.core_config):
            params = list(net.parameters())
            self.register_optimizer(
                module_id=module_id,
                optimizer_name=name,
                optimizer=adam(params, lr),
                params=params,
                lr_or_lr_schedule=lr,
            )

    def _make_modules_ddp_if_necessary(self) -> None:
        """No DDP wrapper: core.update has several backward passes per step (critic,
        actor, PPO epochs), so gradients are all-reduced explicitly in ``grad_hook``."""

    def _allreduce_grads(self, params: list[torch.nn.Parameter]) -> None:
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self._world
        offset = 0
        for p, g in zip(params, grads):
            numel = g.numel()
            p.grad = flat[offset : offset + numel].view_as(p)
            offset += numel

    # ---- data ------------------------------------------------------------------------
    def load_data(
        self, splits: list, stats_keys: tuple[str, ...] = ()
    ) -> tuple[int, dict[str, list]]:
        """Consume this learner's split of the Ray Data stream into a device buffer, and
        sum its rows' moments of ``stats_keys`` on the way (``moment_sums``; the driver
        adds every learner's up), so input normalisation needs no second pass over the
        data. Returns (rows, moment sums)."""
        split = splits[self._rank] if len(splits) > 1 else splits[0]
        parts: dict[str, list[np.ndarray]] = defaultdict(list)
        for b in split.iter_batches(batch_size=65536, batch_format="numpy"):
            for k, v in b.items():
                parts[k].append(np.asarray(v))
        if not parts:
            raise ValueError(f"learner {self._rank}: its data split is empty")
        arrays = {k: np.concatenate(v) for k, v in parts.items()}
        sums = moment_sums([arrays], stats_keys)
        self._buffer = DeviceBuffer(arrays, self._device)
        return self._buffer.size, sums

    def set_input_stats(self, stats: dict[str, np.ndarray]) -> None:
        """The whole dataset's input statistics (computed once, by the driver), so every
        learner normalises identically; they become buffers of the module's networks."""
        self.module[DEFAULT_MODULE_ID].nets.set_input_stats(stats)

    def input_stats(self) -> dict[str, np.ndarray]:
        return {
            k: v.cpu().numpy() for k, v in self.module[DEFAULT_MODULE_ID].nets.input_stats().items()
        }

    # ---- updates ---------------------------------------------------------------------
    def run_updates(self, num_updates: int, batch_size: int) -> dict[str, Any]:
        """``num_updates`` PLCQL updates from the buffer; returns reduced metrics."""
        if self._buffer is None:
            raise RuntimeError("load_data() must run before run_updates()")
        sums = MetricSums()
        t_data = 0.0
        t0 = time.perf_counter()
        for _ in range(num_updates):
            td = time.perf_counter()
            batch = self._buffer.sample(batch_size, self._updater.gen)
            t_data += time.perf_counter() - td
            sums.add(self._updater.update(batch))
        params_ok = torch.stack(
            [torch.isfinite(p).all() for p in self.module[DEFAULT_MODULE_ID].nets.parameters()]
        ).all()
        means = sums.means()  # the iteration's one host sync
        # a NaN or inf in a loss, gradient norm or parameter ends the run here, before any
        # checkpoint of this iteration is written (NonFiniteError names update and quantity)
        sums.check_finite(params_ok, last_update=self._updater.num_updates)
        wall = time.perf_counter() - t0
        mid = DEFAULT_MODULE_ID
        for k, v in means.items():
            self.metrics.log_value((mid, k), v, window=1)
        self.metrics.log_value((mid, keys.PERF_UPDATES_PER_S), num_updates / wall, window=1)
        self.metrics.log_value((mid, keys.PERF_UPDATE_MS), 1e3 * wall / num_updates, window=1)
        self.metrics.log_value((mid, keys.PERF_DATA_WAIT_FRAC), t_data / wall, window=1)
        self.metrics.log_value((mid, keys.NUM_UPDATES), self._updater.num_updates, window=1)
        speed = self._updater.speed
        self.metrics.log_value(
            (mid, keys.PERF_PENALTY_BF16), float(speed.penalty_precision == "bfloat16"), window=1
        )
        self.metrics.log_value((mid, keys.PERF_COMPILED), float(speed.compile), window=1)
        self.metrics.log_value(
            (mid, keys.PERF_COMPILE_S), speed.measured.get("compile_s", 0.0), window=1
        )
        self.metrics.log_value((mid, keys.PERF_SPEED_SETUP_S), self._speed_setup_s, window=1)
        return self.metrics.reduce()

    def speed_choice(self) -> dict[str, Any]:
        """The resolved speed settings, why, and what was measured (``SpeedChoice``)."""
        return {**self._updater.speed.to_dict(), "setup_s": self._speed_setup_s}

    def compute_loss_for_module(self, *, module_id, config, batch, fwd_out):
        raise NotImplementedError("PLCQL computes its losses in plcql_ray.core.update")

    # ---- state -------------------------------------------------------------------------
    def actor_state(self) -> dict[str, Any]:
        return self.module[DEFAULT_MODULE_ID].actor_state()

    def get_state(self, components=None, *, not_components=None, **kwargs):
        state = super().get_state(components, not_components=not_components, **kwargs)
        if self._check_component(CORE_STATE, components, not_components):
            state[CORE_STATE] = {
                "rng": self._updater.gen.get_state().numpy(),
                "num_updates": self._updater.num_updates,
                "speed": self._updater.speed.to_dict() if self._updater.speed else None,
            }
        return state

    def restore_from_path(self, path, *args, **kwargs) -> None:
        """RLlib's, reading state files as plain data only (this process's side of
        ``PLCQL.restore_from_path``: remote learners load their own files)."""
        from plcql_ray.runstate import state_unpickling

        with state_unpickling(path):
            super().restore_from_path(path, *args, **kwargs)

    def set_state(self, state) -> None:
        super().set_state(state)
        if CORE_STATE in state:
            core = state[CORE_STATE]
            self._updater.gen.set_state(torch.as_tensor(np.asarray(core["rng"]), dtype=torch.uint8))
            self._updater.num_updates = int(core["num_updates"])
            if core.get("speed"):  # keep what "auto" chose before: the same numerics
                self._updater.restore_speed(core["speed"])
                self._updater.prepare_compiled(int(self.config.train_batch_size_per_learner))
            if self._rank > 0:  # the checkpoint holds rank 0's stream; keep ranks distinct
                self._updater.gen.manual_seed(
                    int(self.config.seed or 0) + 7919 * self._rank + self._updater.num_updates
                )
