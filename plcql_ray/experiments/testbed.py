"""Trials on the PAR testbed (``toy/par-coverage``, docs/par-testbed.md) in this process:
the core updater on the dataset's arrays, and the exact value of the actors per state
kind at every evaluation, beside the PAR policy's E[k | s] in each kind's risky state.
A trial of a few thousand updates takes seconds; the runner runs a grid of them under
the ``testbed`` protocol as it runs any other."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from plcql_ray.core.batch import Batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

# the testbed's learner, where a cell says nothing: its inputs are one-hot (no
# normalisation), its networks small; everything else is CoreConfig's default
TESTBED_TRAINING: dict[str, Any] = {
    "input_norm": "none",
    "critic_hidden": [64, 64],
    "actor_hidden": [32, 32],
    "par_hidden": [32, 32],
}


# performance knobs (no effect on the math) the testbed's tiny networks do not gain from
_FIXED = {"compile": False, "penalty_precision": "float32"}


def _arrays(path: str) -> dict[str, np.ndarray]:
    from plcql_ray.data.reader import load_arrays

    return load_arrays(path)


class TestbedTrial:
    """One (variant, seed) on a testbed dataset, run in steps of ``eval_every`` updates."""

    def __init__(
        self,
        task_id: str,
        dataset: str,
        training: dict[str, Any],
        seed: int,
        batch_size: int = 256,
        threads: int = 1,
    ):
        from plcql_ray.data.reader import load_card
        from plcql_ray.envs import get_task

        torch.set_num_threads(threads)
        self.task = get_task(task_id)
        card = load_card(dataset)
        self.cfg = testbed_training(training)
        self.up = PLCQLUpdater(self.cfg, AgentSpec.from_card(card), seed=seed)
        self.a = _arrays(dataset)
        self.rows = len(self.a["reward"])
        self.rng = np.random.default_rng(seed)
        self.batch_size = batch_size
        self.updates = 0
        self.seconds = 0.0
        self._risky_rows: dict[str, int] = {}

    def step(self, updates: int) -> dict[str, Any]:
        """``updates`` more updates, then the exact evaluation and the learner's metrics
        (the mean over these updates of each)."""
        t0 = time.perf_counter()
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}
        for _ in range(updates):
            idx = self.rng.integers(0, self.rows, self.batch_size)
            b = Batch.from_arrays({k: v[idx] for k, v in self.a.items()})
            for k, v in self.up.update(b).metrics().items():
                if np.isfinite(v):
                    sums[k] = sums.get(k, 0.0) + float(v)
                    counts[k] = counts.get(k, 0) + 1
        self.updates += updates
        metrics = {k: sums[k] / counts[k] for k in sums}
        metrics["num_updates"] = self.updates
        values = self.evaluate()
        metrics.update({f"par/expected_k_{k}": v for k, v in self.expected_k().items()})
        for kind, rates in self.replacement_rates().items():
            metrics.update({f"par/replaced_{kind}_{i}": v for i, v in enumerate(rates)})
        self.seconds += time.perf_counter() - t0
        return {"values": values, "metrics": metrics, "seconds": self.seconds}

    def evaluate(self) -> dict[str, float]:
        nets = self.up.nets

        def act(obs: np.ndarray) -> np.ndarray:
            return nets.act(torch.as_tensor(obs)).numpy()

        return self.task.exact_values(act)

    @torch.no_grad()
    def target_draws(self, kind: str, draws: int = 8192) -> torch.Tensor:
        """(draws, n) bool: which agents the updater's own PAR target replaces at
        ``draws`` copies of a dataset transition whose next state is ``kind``'s risky
        state (where k matters): the variant's k, drawn by ``pi_par`` or fixed, and its
        subset, through ``PLCQLUpdater.par_target`` itself. Measured, never configured;
        the updater's generator is put back, so training is not touched."""
        if kind not in self._risky_rows:
            risky = self.task.risky_state(kind).astype(np.float32)
            hit = np.flatnonzero(
                np.all(np.isclose(self.a["next_state"], risky), axis=1)
                & ~self.a["terminated"].astype(bool)
            )
            if not len(hit):
                raise ValueError(
                    f"{self.task.spec.task_id}: no transition reaches the {kind} kind's risky state"
                )
            self._risky_rows[kind] = int(hit[0])
        row = self._risky_rows[kind]
        b = Batch.from_arrays(
            {k: np.repeat(v[row : row + 1], draws, axis=0) for k, v in self.a.items()}
        )
        state = self.up.gen.get_state()
        try:
            return self.up.par_target(b).mask.bool()
        finally:
            self.up.gen.set_state(state)

    def expected_k(self) -> dict[str, float]:
        """E[k | s'] in each kind's risky state, measured from the target's draws."""
        return {
            kind: float(self.target_draws(kind).sum(-1).float().mean()) for kind in self.task.kinds
        }

    def replacement_rates(self) -> dict[str, list[float]]:
        """P(agent i is replaced) in each kind's risky state, measured from the target's
        draws (8,192 of them from a fixed point of the generator: a standard error of at
        most 0.006)."""
        return {
            kind: [float(v) for v in self.target_draws(kind).float().mean(0)]
            for kind in self.task.kinds
        }


def run_trial(
    task_id: str,
    dataset: str,
    training: dict[str, Any],
    seed: int,
    num_updates: int,
    eval_every: int,
    batch_size: int = 256,
) -> Iterator[dict[str, Any]]:
    t = TestbedTrial(task_id, dataset, training, seed, batch_size)
    for _ in range(num_updates // eval_every):
        yield t.step(eval_every)


def testbed_training(cell_training: dict[str, Any]) -> CoreConfig:
    """The CoreConfig a testbed cell trains with (checked before any trial starts)."""
    return CoreConfig.from_dict({**TESTBED_TRAINING, **cell_training, **_FIXED})


def tune_trainable():
    """``TestbedTrainable``: a Tune trainable running one testbed cell, one evaluation per
    iteration, reporting in the rows ``experiments.report`` reads (``eval``,
    ``learners/default_policy``, ``experiment``), with the exact value per state kind."""
    import pickle

    from ray import tune

    from plcql_ray.experiments.spec import Cell

    class TestbedTrainable(tune.Trainable):
        def reset_config(self, new_config):  # Tune reuses this process for the next cell
            self.setup(new_config)
            return True

        def setup(self, config):
            t0 = time.perf_counter()
            self.cell = Cell.from_dict(config["cell"])
            self.trial = TestbedTrial(
                self.cell.task,
                config["cell"]["dataset"],
                self.cell.training,
                self.cell.seed,
                batch_size=self.cell.trial["batch_size"],
            )
            self.setup_s = time.perf_counter() - t0

        def step(self):
            c, t = self.cell, self.cell.trial
            r = self.trial.step(t["eval_every"])
            card_refs = self.trial.task.spec.reference_returns
            values = r["values"]
            from plcql_ray.core.spec import normalised_score

            score = normalised_score(values["mean"], card_refs["random"], card_refs["expert"])
            return {
                "eval": {
                    "iteration": self.iteration + 1,
                    "return_mean": values["mean"],
                    "score_mean": score,
                    "per_kind": values,
                },
                "learners": {"default_policy": r["metrics"]},
                "experiment": {
                    "cell": c.name,
                    "task": c.task,
                    "quality": c.quality,
                    "label": c.label,
                    "seed": c.seed,
                    "iterations": t["num_updates"] // t["eval_every"],
                    "setup_s": self.setup_s,
                    "cpus": 1.0,
                    "gpus": 0.0,
                },
            }

        def save_checkpoint(self, checkpoint_dir):
            tr = self.trial
            state = {
                "updater": tr.up.state_dict(),
                "rng": tr.rng.bit_generator.state,
                "updates": tr.updates,
                "seconds": tr.seconds,
            }
            with open(f"{checkpoint_dir}/testbed.pkl", "wb") as f:
                pickle.dump(state, f)

        def load_checkpoint(self, checkpoint_dir):
            with open(f"{checkpoint_dir}/testbed.pkl", "rb") as f:
                state = pickle.load(f)
            tr = self.trial
            tr.up.load_state_dict(state["updater"])
            tr.rng.bit_generator.state = state["rng"]
            tr.updates, tr.seconds = state["updates"], state["seconds"]

    return TestbedTrainable
