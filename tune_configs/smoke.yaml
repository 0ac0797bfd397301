# A few tiny trials that finish in minutes on 2 CPUs: checks the whole sweep path
# (Optuna suggestions, ASHA stopping, Ray Data inside trials, outputs, resume).
name: smoke
defaults: defaults.yaml
num_samples: 4
max_concurrent_trials: 2
seed: 0
scheduler: {type: asha, grace_period: 1, reduction_factor: 2}
trial:
  num_updates: 80
  updates_per_iteration: 20        # 4 iterations, each ends with an evaluation
  batch_size: 128
  eval_episodes: 4
  eval_workers: 1
  eval_num_cpus: 0.5
  data_num_cpus: 0.5
training:
  critic_hidden: [32, 32]
  actor_hidden: [32, 32]
  compile: false                   # tiny trials: no compilation, no speed measurement
  penalty_precision: float32
search:
  temperature: {type: loguniform, low: 0.1, high: 10.0}
  alpha: {type: loguniform, low: 0.1, high: 5.0}
  ensemble_size: {type: choice, values: [2, 5, 10]}
tasks:
  - task: mpe/spread
    quality: random
