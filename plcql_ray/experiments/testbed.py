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
TESTBED_TRAINING: dict[str, Any] = {"input_norm": "none", "critic_hidden": [64, 64],
                                    "actor_hidden": [32, 32], "par_hidden": [32, 32]}


# performance knobs (no effect on the math) the testbed's tiny networks do not gain from
_FIXED = {"compile": False, "penalty_precision": "float32"}


def _arrays(path: str) -> dict[str, np.ndarray]:
    from plcql_ray.data.reader import load_arrays

    return load_arrays(path)


class TestbedTrial:
    """One (variant, seed) on a testbed dataset, run in steps of ``eval_every`` updates."""

    def __init__(self, task_id: str, dataset: str, training: dict[str, Any], seed: int,
                 batch_size: int = 256, threads: int = 1):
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
    def expected_k(self) -> dict[str, float]:
        """E[k | s'] of the PAR policy in each kind's risky state (where k matters); the
        fixed-k variants' own k."""
        n = self.up.spec.n_agents
        out = {}
        for kind in self.task.kinds:
            s = torch.as_tensor(self.task.risky_state(kind))[None]
            if self.cfg.uses_par_policy:
                p = torch.softmax(self.up.nets.par.logits(s), -1)[0]
                out[kind] = float((p * torch.arange(1, n + 1)).sum())
            else:
                out[kind] = float(self.cfg.k if self.cfg.spec.target == "fixed" else n)
        return out


    @torch.no_grad()
    def replacement_rates(self, draws: int = 8192) -> dict[str, list[float]]:
        """P(agent i is replaced) in each kind's risky state: E[k] / n for a uniform
        subset (and the fixed variants); for ``par_agents: scored`` the share of
        ``draws`` draws of (k, subset) from the PAR policy (a fixed generator, so a
        standard error of at most 0.006)."""
        from plcql_ray.core import par as P

        n = self.up.spec.n_agents
        if self.cfg.par_agents != "scored":
            return {kind: [ek / n] * n for kind, ek in self.expected_k().items()}
        g = torch.Generator().manual_seed(0)
        out = {}
        for kind in self.task.kinds:
            s = torch.as_tensor(self.task.risky_state(kind))[None]
            logits, scores = self.up.nets.par.logits_and_scores(s)
            k = P.sample_categorical(logits.expand(draws, n), g) + 1
            mask, _ = P.scored_subset(k, scores.expand(draws, n), g)
            out[kind] = [float(v) for v in mask.float().mean(0)]
        return out


def run_trial(task_id: str, dataset: str, training: dict[str, Any], seed: int,
              num_updates: int, eval_every: int, batch_size: int = 256
              ) -> Iterator[dict[str, Any]]:
    t = TestbedTrial(task_id, dataset, training, seed, batch_size)
    for _ in range(num_updates // eval_every):
        yield t.step(eval_every)


def testbed_training(cell_training: dict[str, Any]) -> CoreConfig:
    """The CoreConfig a testbed cell trains with (checked before any trial starts)."""
    return CoreConfig.from_dict({**TESTBED_TRAINING, **cell_training, **_FIXED})


def _tune_trainable():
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
            self.trial = TestbedTrial(self.cell.task, config["cell"]["dataset"],
                                      self.cell.training, self.cell.seed,
                                      batch_size=self.cell.trial["batch_size"])
            self.setup_s = time.perf_counter() - t0

        def step(self):
            c, t = self.cell, self.cell.trial
            r = self.trial.step(t["eval_every"])
            card_refs = self.trial.task.spec.reference_returns
            values = r["values"]
            from plcql_ray.core.spec import normalised_score

            score = normalised_score(values["mean"], card_refs["random"], card_refs["expert"])
            return {
                "eval": {"iteration": self.iteration + 1, "return_mean": values["mean"],
                         "score_mean": score, "per_kind": values},
                "learners": {"default_policy": r["metrics"]},
                "experiment": {"cell": c.name, "task": c.task, "quality": c.quality,
                               "label": c.label, "seed": c.seed,
                               "iterations": t["num_updates"] // t["eval_every"],
                               "setup_s": self.setup_s, "cpus": 1.0, "gpus": 0.0},
            }

        def save_checkpoint(self, checkpoint_dir):
            tr = self.trial
            state = {"updater": tr.up.state_dict(), "rng": tr.rng.bit_generator.state,
                     "updates": tr.updates, "seconds": tr.seconds}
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
