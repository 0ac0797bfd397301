# Table 1's cell (spread-omar medium-replay) at CFCQL's budget (the paper protocol:
# 10,000 critic updates, the dataset as collected at paper scale, an evaluation every
# 1,000 updates): PLCQL against its fixed-k baselines, the comparison the paper's
# Table 1 makes (95.4 against 58.2 for k = 1 and 52.2 for k = n there), and PLCQL with
# the coverage-priced reward (docs/par-testbed.md). Trained as CFCQL's code trains on MPE
# and as experiments/paper/ablation_spread_omar.yaml and par_choice_spread_omar.yaml do
# (input BatchNorm with batch statistics, lr 0.01, the penalty in float32): with the
# dataset's fixed statistics CFCQL's own code collapses on this cell, so the budget is the
# only thing that differs from the `small` grids on it.
name: budget_spread_omar_medium_replay
protocol: paper
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql: {variant: plcql}
  fixed-k1: {variant: fixed-k, k: 1}
  k-n: {variant: k-n}
  plcql-coverage: {variant: plcql, bandit_reward: coverage-priced}
