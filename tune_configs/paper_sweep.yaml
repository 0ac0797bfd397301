# PLCQL's sweep parameters from the paper: temperature T, conservative weight alpha and
# ensemble size E, searched per task and dataset quality with Optuna (TPE) and ASHA.
# Tasks listed are those whose datasets this project builds; add tag/world/HalfCheetah
# entries (with CFCQL's alpha as the centre of each range) as their datasets land.
name: paper_sweep
defaults: defaults.yaml            # base training settings (overridden by `training:`)
num_samples: 32                    # Optuna trials per task/quality
max_concurrent_trials: 2
seed: 0
scheduler: {type: asha, grace_period: 2, reduction_factor: 2}
trial:
  num_updates: 20000               # budget of a trial that is not stopped early
  updates_per_iteration: 2000      # one evaluation (and ASHA decision) per iteration
  batch_size: 1024
  eval_episodes: 50
  eval_workers: 1
  num_learners: 0
  num_gpus_per_learner: 0          # 1 on a GPU cluster
training:
  compile: true
  penalty_precision: bfloat16
search:
  temperature: {type: loguniform, low: 0.05, high: 20.0}
  alpha: {type: loguniform, low: 0.1, high: 10.0}
  ensemble_size: {type: choice, values: [2, 5, 10, 20]}
tasks:
  - task: mpe/spread
    quality: random
    alpha: {type: loguniform, low: 0.1, high: 2.5}   # around CFCQL's 0.5
