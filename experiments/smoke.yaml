# Two tiny trials that finish in a minute or two on 2 CPUs: the whole experiment path
# (Tune grid, RLlib PLCQL trials, evaluations, checkpoints, resume, report). Part of the
# test suite (tests/experiments/test_runner.py).
name: smoke
protocol: small
seeds: [0]
tasks:
  - {task: mpe/spread, quality: random}
variants:
  plcql: {variant: plcql}
  cfcql: {variant: cfcql}
training:
  critic_hidden: [32, 32]
  actor_hidden: [32, 32]
  ensemble_size: 2
  compile: false                 # tiny trials: no compilation, no speed measurement
  penalty_precision: float32
trial:
  num_updates: 60
  eval_every: 20                 # 3 evaluations, the score averages all three
  eval_episodes: 4
  batch_size: 128
