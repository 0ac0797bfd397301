# The ablation's spread-omar column at CFCQL's own budget: 10,000 critic updates (the
# `paper` protocol's) on the small medium-replay dataset, for the variants whose order
# the paper claims (PLCQL above fixed k = 1 and k = n, w = 1 below PLCQL). At the small
# protocol's 1,500 updates the critics are far from fitted: their Q on the data's (s, a)
# averages 18.0 at the end (docs/results/paper/ablation_spread_omar.md) where the data's own
# discounted return-to-go averages 70.5 at the training scale, and every curve is still
# rising, so the ablation there cannot test the ordering. Settings as the ablation's.
# About an hour per trial on one core of the 2-core machine: run it across sessions
# (the runner resumes) or on a cluster.
name: budget_spread_omar
protocol: small
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql: {variant: plcql}
  k-n: {variant: k-n}
  fixed-k1: {variant: fixed-k, k: 1}
  w1: {variant: plcql-w1}
trial: {num_updates: 10000, eval_every: 1000}
