"""Run-level defaults shared by the entry points (``train``, ``tune``).

The algorithm's own defaults are ``plcql_ray.core.config.CoreConfig`` (mirrored in
``tune_configs/defaults.yaml``); this module holds what the *jobs* add on top.
"""

from __future__ import annotations

from typing import Any

# Speed settings of every job: resolved for the machine at start-up (bf16 penalty matmuls
# only where the device has native bf16 and they measured faster; compiled only where
# that measured faster). Same math; see plcql_ray/core/speed/choice.py.
SPEED_TRAINING: dict[str, Any] = {"compile": "auto", "penalty_precision": "auto"}

# What every job runs with unless told otherwise: the one table `train`, `tune` and
# `PLCQLConfig` read (a job's own table below changes only what it must, and says why).
RUN_DEFAULTS: dict[str, Any] = {
    "batch_size": 1024,  # minibatch per learner (CFCQL's MPE batch)
    "num_learners": 0,  # 0: learn in the driver; N: N Ray learner actors
    "num_gpus_per_learner": 0,
    "num_cpus_per_learner": 1,
    "updates_per_iteration": 50,  # PLCQL updates per learner per algo.train() call
    "eval_episodes": 50,  # episodes per evaluation
    "eval_workers": 2,  # parallel evaluation workers
    "eval_num_cpus": 0.5,  # CPUs per evaluation worker
    "data_num_cpus": 0.5,  # CPUs per Ray Data read / pre-learner task
    "seed": 0,
}

# `python -m plcql_ray.train`: the built-in default run (mpe/spread medium-replay).
TRAIN_DEFAULTS: dict[str, Any] = {
    **RUN_DEFAULTS,
    "num_updates": 2500,
    "eval_every": 500,  # updates between evaluations
    "checkpoint_every": 500,  # updates between checkpoints
}

# A Tune trial (`python -m plcql_ray.tune`).
TRIAL_DEFAULTS: dict[str, Any] = {
    **RUN_DEFAULTS,
    "num_updates": 2000,
    "updates_per_iteration": 250,  # each iteration ends with the evaluation ASHA decides on
    "eval_episodes": 20,
    "eval_workers": 1,  # trials run side by side; one worker each keeps them schedulable
    "max_failures": 2,  # retries of a failed trial from its last checkpoint
}
