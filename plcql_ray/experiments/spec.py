"""Experiment files: a grid of (task, quality, variant, seed) cells and their protocol.

An experiment file (``experiments/*.yaml``)::

    name: ablation_spread
    protocol: small                 # small | paper (budgets and evaluation, below)
    seeds: [0, 1, 2, 3, 4]
    tasks:
      - {task: mpe/spread, quality: medium-replay}
      - {task: mpe/tag, quality: expert, training: {alpha: 2.0}}   # per-task fields
      - {task: mpe/world, quality: random, dataset: s3://bucket/world-random}  # own data
    variants:                       # label -> PLCQL fields of that row
      plcql: {variant: plcql}
      fixed-k1: {variant: fixed-k, k: 1}
    training: {}                    # PLCQL fields for every cell (the variants' win)
    trial: {}                       # overrides of the protocol's run settings

Every error names the file and the key. The evaluation protocol is the same for every
cell of a file: the evaluation episodes are seeded from ``eval_seed`` (the same episodes
for every variant and seed), and a run's score is the mean of its last ``last_evals``
evaluations (the last one alone is reported beside it).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from plcql_ray.core.config import ConfigError, CoreConfig, check_fields, read_yaml_mapping
from plcql_ray.defaults import SPEED_TRAINING
from plcql_ray.paths import find_shipped, missing_shipped
from plcql_ray.tracking import Tracking

GRID_FILE = "experiment.json"  # the experiment as run (cells, protocol), beside Tune's state

# Run settings of a trial and their defaults (a protocol changes the budgets).
TRIAL_KEYS: dict[str, Any] = {
    "num_updates": None,  # from the protocol
    "eval_every": None,  # updates between evaluations (from the protocol)
    "eval_episodes": None,  # per evaluation (from the protocol)
    "last_evals": 3,  # the score averages the last N evaluations
    "eval_seed": 1_000_003,  # base seed of every evaluation's episodes
    "batch_size": 1024,
    "num_learners": 0,
    "num_cpus_per_learner": 1,
    "num_gpus_per_learner": 0,
    "eval_workers": 1,  # 1: evaluation plays inline in the trial's process
    "eval_num_cpus": 0.5,
    "data_num_cpus": 0.5,
    "dataset_scale": None,  # from the protocol: "small" or "paper"
    "dataset_seed": 0,  # every cell of a task reads the same dataset
    "max_failures": 2,  # retries of a failed trial from its last checkpoint
}


@dataclass(frozen=True)
class Protocol:
    """Budgets and evaluation of a protocol; per task family where they differ."""

    name: str
    scale: str
    updates: dict[str, int]  # task-id prefix -> critic updates ("" matches every task)
    evals_per_run: int  # evaluations over the run (eval_every = updates / this)
    episodes: dict[str, int]  # task-id prefix -> episodes per evaluation
    describe: str

    def _lookup(self, table: dict[str, int], task: str) -> int:
        best = max((p for p in table if task.startswith(p)), key=len)
        return table[best]

    def settings(self, task: str) -> dict[str, Any]:
        n = self._lookup(self.updates, task)
        return {
            "num_updates": n,
            "eval_every": n // self.evals_per_run,
            "eval_episodes": self._lookup(self.episodes, task),
            "dataset_scale": self.scale,
        }


PROTOCOLS: dict[str, Protocol] = {
    # CFCQL's own budgets: spread and tag 200k env steps at one round (5 critic updates)
    # per 100 steps = 10,000 critic updates; world one round per 20 of 100k = 25,000;
    # HalfCheetah one round per 10 of 1M = 500,000. Datasets at OMAR's sizes.
    "paper": Protocol(
        "paper",
        "paper",
        {"": 10_000, "mpe/world": 25_000, "mamujoco/": 500_000, "smax/": 10_000},
        10,
        {"": 100, "mamujoco/": 10},
        "CFCQL's budgets (10,000 critic updates on spread and tag, 25,000 on world, "
        "500,000 on HalfCheetah; SMAX: 10,000, ours, CFCQL's QMIX learners count episodes "
        "not updates), paper-scale datasets, 10 evaluations per run",
    ),
    # What the 2-core machine runs: the ablation (2 tasks x 5 variants x 5 seeds) within
    # 2.5 hours; see docs/results.md for the seed-to-seed spread this gives.
    "small": Protocol(
        "small",
        "small",
        {"": 1_500, "mamujoco/": 3_000},
        6,
        {"": 100, "mamujoco/": 10},
        "1,500 critic updates on MPE (3,000 on MaMuJoCo), small datasets, 6 evaluations per run",
    ),
    # The PAR testbed (toy/par-coverage): in-process trials of the core update with the
    # exact value per state kind at every evaluation (no episodes: the value is exact)
    "testbed": Protocol(
        "testbed",
        "small",
        {"": 1_500},
        6,
        {"": 0},
        "1,500 updates of the core learner in the trial's process on the testbed's "
        "20,000-transition dataset, the actors' exact value per state kind at 6 "
        "evaluations (experiments/testbed.py)",
    ),
}


@dataclass(frozen=True)
class Cell:
    """One trial: a task, a quality, a labelled variant and a seed."""

    task: str
    quality: str
    label: str
    seed: int
    training: dict[str, Any] = field(default_factory=dict, hash=False)  # PLCQL fields
    trial: dict[str, Any] = field(default_factory=dict, hash=False)  # run settings

    @property
    def name(self) -> str:
        return re.sub(
            r"[^A-Za-z0-9_.-]+", "-", f"{self.task}-{self.quality}-{self.label}-s{self.seed}"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "quality": self.quality,
            "label": self.label,
            "seed": self.seed,
            "training": dict(self.training),
            "trial": dict(self.trial),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Cell:
        return cls(
            d["task"],
            d["quality"],
            d["label"],
            int(d["seed"]),
            dict(d.get("training") or {}),
            dict(d.get("trial") or {}),
        )


def grid_parts(meta: dict[str, Any]) -> list[dict[str, Any]]:
    """The parts of a grid's output (``experiment.json``'s ``parts``): each one Tune
    experiment, ``{"dir": its folder, "only": the --only that started it or None,
    "cells": cell names}``. A grid run as a whole, or written before parts existed, is
    one part in the folder named after the grid."""
    parts = meta.get("parts")
    if parts:
        return [dict(p) for p in parts]
    return [
        {
            "dir": meta["name"],
            "only": None,
            "cells": [Cell.from_dict(c).name for c in meta.get("cells") or []],
        }
    ]


@dataclass
class Experiment:
    name: str
    path: str
    protocol: Protocol
    seeds: list[int]
    tasks: list[tuple[str, str]]
    variants: dict[str, dict[str, Any]]
    training: dict[str, Any]
    trial: dict[str, Any]
    cells: list[Cell]
    track: Tracking = field(default_factory=Tracking)  # MLflow / W&B (``track:``)
    # seed -> "chose" or "confirm" (``seeds: {chose: [...], confirm: [...]}``); empty: one set
    seed_roles: dict[int, str] = field(default_factory=dict)

    def describe(self) -> str:
        return (
            f"experiment {self.name!r} ({self.path}): {len(self.tasks)} task(s) x "
            f"{len(self.variants)} variant(s) x {len(self.seeds)} seed(s) = "
            f"{len(self.cells)} trials, protocol {self.protocol.name!r}"
        )


KNOWN_KEYS = ("name", "protocol", "seeds", "tasks", "variants", "training", "trial", "track")


def _check_training(fields: dict[str, Any], where: str) -> None:
    if not isinstance(fields, dict):
        raise ConfigError(f"{where}: expected a mapping of PLCQL fields, found {fields!r}")
    check_fields(fields, where)


def find_experiment(path: str | Path) -> Path:
    """``path`` itself where it exists; else a name (``paper/ablation_spread``, or a bare
    ``ablation_spread``, ``.yaml`` optional) looked up in ``experiments/`` under the current
    directory, then in the checkout's or the installed package's shipped files."""
    try:
        return find_shipped("experiments", path)
    except ValueError as e:
        raise ConfigError(str(e)) from None


def load_experiment(path: str | Path, protocol: str | None = None) -> Experiment:
    """Parse and validate an experiment file into its cells (no Ray, no data read).
    ``protocol``: use this protocol instead of the file's (what its grid would cost or
    give at another budget; the file's ``trial`` overrides still apply)."""
    path = find_experiment(path)
    where = str(path)
    y = read_yaml_mapping(path, where, missing_shipped("experiments"), list(KNOWN_KEYS))
    proto_name = protocol or y.get("protocol", "small")
    if proto_name not in PROTOCOLS:
        raise ConfigError(
            f"{where}: protocol: expected one of {sorted(PROTOCOLS)}, found {proto_name!r}"
        )
    protocol = PROTOCOLS[proto_name]
    seeds, seed_roles = _seeds(y.get("seeds", [0]), where)
    tasks, task_training, task_datasets = _tasks(y.get("tasks") or [], where)
    if not tasks:
        raise ConfigError(f"{where}: tasks: list at least one {{task, quality}}")
    variants = y.get("variants")
    if not isinstance(variants, dict) or not variants:
        raise ConfigError(f"{where}: variants: expected a mapping label -> PLCQL fields")
    for label, fields_ in variants.items():
        fields_ = fields_ or {}
        _check_training(fields_, f"{where}: variants.{label}")
        variants[label] = dict(fields_)
    training = dict(y.get("training") or {})
    _check_training(training, f"{where}: training")
    trial = dict(y.get("trial") or {})
    bad = sorted(set(trial) - set(TRIAL_KEYS))
    if bad:
        raise ConfigError(f"{where}: trial: unknown key(s) {bad}; known: {sorted(TRIAL_KEYS)}")

    grid = _grid(tasks, task_training, task_datasets, variants, training, trial, protocol, where)
    # seed-major: the whole grid at seed 0 first, then at seed 1, ...: a grid stopped
    # part way (a session's time, a cluster's budget) holds every cell's comparison at the
    # seeds it reached, not all seeds of its first variants only
    cells = [
        Cell(task, quality, label, int(seed), train, dict(run))
        for seed in seeds
        for task, quality, label, train, run in grid
    ]
    return Experiment(
        name=str(y.get("name", path.stem)),
        path=where,
        protocol=protocol,
        seeds=list(seeds),
        tasks=tasks,
        variants=variants,
        training=training,
        trial=trial,
        cells=cells,
        track=Tracking.of(y.get("track"), f"{where}: track"),
        seed_roles=seed_roles,
    )


def _tasks(entries: list, where: str):
    """The file's tasks: (task, quality) keys in order, each one's training fields and its
    own dataset where it names one."""
    from plcql_ray.envs import is_registered

    tasks = []
    task_training: dict[tuple[str, str], dict[str, Any]] = {}
    task_datasets: dict[tuple[str, str], str] = {}
    for i, t in enumerate(entries):
        if (
            not isinstance(t, dict)
            or not {"task", "quality"} <= set(t)
            or not set(t) <= {"task", "quality", "training", "dataset"}
        ):
            raise ConfigError(
                f"{where}: tasks[{i}]: expected {{task: ..., quality: ..., "
                f"[training: {{PLCQL fields}}], [dataset: PATH]}}, found {t!r}"
            )
        if not is_registered(t["task"]):
            raise ConfigError(f"{where}: tasks[{i}].task: unknown task {t['task']!r}")
        key = (str(t["task"]), str(t["quality"]))
        if key in task_training:
            raise ConfigError(f"{where}: tasks[{i}]: {key[0]} {key[1]} is listed twice")
        task_training[key] = dict(t.get("training") or {})
        _check_training(task_training[key], f"{where}: tasks[{i}].training")
        if t.get("dataset"):  # a dataset of one's own instead of the cached build
            task_datasets[key] = str(t["dataset"])
        tasks.append(key)
    return tasks, task_training, task_datasets


def _grid(tasks, task_training, task_datasets, variants, training, trial, protocol, where):
    """(task, quality, label, training, trial settings) per task and variant, each one's
    budget and settings checked: the file's training, then the task's (e.g. CFCQL's
    alpha), then the variant's."""
    grid = []  # (task, quality, label, training, trial) per task and variant
    for task, quality in tasks:
        run = {
            **TRIAL_KEYS,
            **protocol.settings(task),
            **trial,
            "dataset": task_datasets.get((task, quality)),
        }
        if run["eval_every"] <= 0 or run["num_updates"] % run["eval_every"]:
            raise ConfigError(
                f"{where}: trial: num_updates ({run['num_updates']}) must be a "
                f"positive multiple of eval_every ({run['eval_every']})"
            )
        if run["num_updates"] // run["eval_every"] < run["last_evals"]:
            raise ConfigError(
                f"{where}: trial: {run['num_updates'] // run['eval_every']} "
                f"evaluations per run, fewer than last_evals "
                f"({run['last_evals']})"
            )
        for label, fields_ in variants.items():
            # the file's training, then the task's (e.g. CFCQL's alpha), then the variant's
            train = {**SPEED_TRAINING, **training, **task_training[(task, quality)], **fields_}
            try:  # the variant's own checks (k in range, ensemble size) before any trial
                CoreConfig.from_dict(train).validate()
            except ConfigError as e:
                raise ConfigError(f"{where}: variants.{label}: {e}") from None
            grid.append((task, quality, str(label), train, run))
    return grid


SEED_ROLES = ("chose", "confirm")


def _seeds(value: Any, where: str) -> tuple[list[int], dict[int, str]]:
    """``seeds``: a list, or ``{chose: [...], confirm: [...]}``: the seeds a setting was
    chosen on and the fresh ones that confirm it (the report gives each its own rows).
    Returns every seed (chose first) and each seed's role (empty for a plain list)."""
    roles: dict[int, str] = {}
    if isinstance(value, dict):
        bad = sorted(set(value) - set(SEED_ROLES))
        if bad or not value.get("confirm"):
            raise ConfigError(
                f"{where}: seeds: a mapping needs 'confirm' (and may have "
                f"'chose'), found keys {sorted(value)}"
            )
        for role in SEED_ROLES:
            for s_ in value.get(role) or []:
                if s_ in roles:
                    raise ConfigError(
                        f"{where}: seeds: seed {s_} is in both 'chose' and "
                        "'confirm' (a confirming seed must be fresh)"
                    )
                roles[s_] = role
        seeds = list(roles)
    else:
        seeds = value
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in seeds)
    ):
        raise ConfigError(
            f"{where}: seeds: expected a non-empty list of integers >= 0 (or "
            f"{{chose: [...], confirm: [...]}}), found {value!r}"
        )
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{where}: seeds: {seeds} repeats a seed")
    return seeds, roles


FILTER_KEYS = {"task": "task", "quality": "quality", "variant": "label", "seed": "seed"}


def select_cells(exp: Experiment, only: str | None) -> Experiment:
    """The experiment restricted to the cells ``only`` names: comma-separated
    ``KEY=VALUE`` terms, KEY one of task, quality, variant (a row label of the file) and
    seed; ``|`` separates alternatives (``task=mpe/tag-omar,variant=bc|ma-td3bc``). Terms
    on different keys must all hold. A term that matches no cell is an error naming it."""
    if not only:
        return exp
    wanted: dict[str, set[str]] = {}
    for term in only.split(","):
        key, sep, value = term.strip().partition("=")
        if not sep or key not in FILTER_KEYS or not value:
            raise ConfigError(
                f"--only {only!r}: term {term!r}: expected KEY=VALUE with KEY "
                f"one of {sorted(FILTER_KEYS)}"
            )
        wanted.setdefault(key, set()).update(v.strip() for v in value.split("|"))
    for key, values in wanted.items():
        have = {str(getattr(c, FILTER_KEYS[key])) for c in exp.cells}
        missing = sorted(values - have)
        if missing:
            raise ConfigError(
                f"--only: {key}={'|'.join(missing)} matches no cell of "
                f"{exp.path} (its {key}s: {', '.join(sorted(have))})"
            )
    cells = [
        c for c in exp.cells if all(str(getattr(c, FILTER_KEYS[k])) in v for k, v in wanted.items())
    ]
    if not cells:
        raise ConfigError(f"--only {only!r}: no cell of {exp.path} matches every term")
    return replace(exp, cells=cells)
