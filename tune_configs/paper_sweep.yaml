# PLCQL's sweep parameters from the paper: temperature T, conservative weight alpha and
# ensemble size E, searched per task and dataset quality with Optuna (TPE) and ASHA.
# Every task and quality this project builds (python -m plcql_ray.data build --task T);
# each alpha range is centred on CFCQL's published alpha for that task and quality.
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
  compile: auto                    # where it measured faster (core/speed/choice.py)
  penalty_precision: auto          # bf16 only where native and measured faster
search:
  temperature: {type: loguniform, low: 0.05, high: 20.0}
  alpha: {type: loguniform, low: 0.1, high: 10.0}
  ensemble_size: {type: choice, values: [2, 5, 10, 20]}
tasks:
  - task: mpe/spread
    quality: random
    alpha: {type: loguniform, low: 0.1, high: 2.5}   # around CFCQL's 0.5
  - task: mpe/spread
    quality: medium-replay
    alpha: {type: loguniform, low: 0.2, high: 5.0}   # around CFCQL's 1.0
  - task: mpe/spread
    quality: medium
    alpha: {type: loguniform, low: 1.0, high: 25.0}   # around CFCQL's 5.0
  - task: mpe/spread
    quality: expert
    alpha: {type: loguniform, low: 0.5, high: 12.5}   # around CFCQL's 2.5
  - task: mpe/tag
    quality: random
    alpha: {type: loguniform, low: 0.1, high: 2.5}   # around CFCQL's 0.5
  - task: mpe/tag
    quality: medium-replay
    alpha: {type: loguniform, low: 0.1, high: 2.5}   # around CFCQL's 0.5
  - task: mpe/tag
    quality: medium
    alpha: {type: loguniform, low: 0.12, high: 3.0}   # around CFCQL's 0.6
  - task: mpe/tag
    quality: expert
    alpha: {type: loguniform, low: 0.4, high: 10.0}   # around CFCQL's 2.0
  - task: mpe/world
    quality: random
    alpha: {type: loguniform, low: 0.1, high: 2.5}   # around CFCQL's 0.5
  - task: mpe/world
    quality: medium-replay
    alpha: {type: loguniform, low: 0.1, high: 2.5}   # around CFCQL's 0.5
  - task: mpe/world
    quality: medium
    alpha: {type: loguniform, low: 0.064, high: 1.6}   # around CFCQL's 0.32
  - task: mpe/world
    quality: expert
    alpha: {type: loguniform, low: 0.06, high: 1.5}   # around CFCQL's 0.3
  - task: mamujoco/halfcheetah-2x3
    quality: random
    alpha: {type: loguniform, low: 0.02, high: 0.5}   # around CFCQL's 0.1
  - task: mamujoco/halfcheetah-2x3
    quality: medium-replay
    alpha: {type: loguniform, low: 0.08, high: 2.0}   # around CFCQL's 0.4
  - task: mamujoco/halfcheetah-2x3
    quality: medium
    alpha: {type: loguniform, low: 0.2, high: 5.0}   # around CFCQL's 1.0
  - task: mamujoco/halfcheetah-2x3
    quality: expert
    alpha: {type: loguniform, low: 0.34, high: 8.5}   # around CFCQL's 1.7
  - task: mamujoco/halfcheetah-6x1
    quality: random
    alpha: {type: loguniform, low: 0.02, high: 0.5}   # around CFCQL's 0.1
  - task: mamujoco/halfcheetah-6x1
    quality: medium-replay
    alpha: {type: loguniform, low: 0.08, high: 2.0}   # around CFCQL's 0.4
  - task: mamujoco/halfcheetah-6x1
    quality: medium
    alpha: {type: loguniform, low: 0.2, high: 5.0}   # around CFCQL's 1.0
  - task: mamujoco/halfcheetah-6x1
    quality: expert
    alpha: {type: loguniform, low: 0.34, high: 8.5}   # around CFCQL's 1.7
