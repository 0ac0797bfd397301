# Table 1's cell (spread-omar medium-replay) at CFCQL's budget (the paper protocol:
# 10,000 critic updates, the dataset as collected at paper scale, an evaluation every
# 1,000 updates): PLCQL against its fixed-k baselines, the comparison the paper's
# Table 1 makes (95.4 against 58.2 for k = 1 and 52.2 for k = n there), and PLCQL with
# the coverage-priced reward (docs/par-testbed.md).
name: budget_spread_omar_medium_replay
protocol: paper
seeds: [0, 1, 2]
training: {penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql: {variant: plcql}
  fixed-k1: {variant: fixed-k, k: 1}
  k-n: {variant: k-n}
  plcql-coverage: {variant: plcql, bandit_reward: coverage-priced}
