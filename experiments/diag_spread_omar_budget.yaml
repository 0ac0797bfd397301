# Follow-up of experiments/diag_spread_omar*.yaml: is spread-omar's failure the budget?
# CFCQL's 10,000 critic updates (the `paper` protocol's) on the small dataset, PLCQL,
# seed 0 (the ablation's -20.9 at 1,500 updates; a trial here is about 25 min on 2 cores), and with a smaller
# reward: the team reward x 0.1 instead of the default x 1/3 (one agent's, CFCQL's), so a
# step's reward averages 1.7 on this data, mpe2 spread's magnitude (-2.8) instead of 5.8.
name: diag_spread_omar_budget
protocol: small
seeds: [0]
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql-10k: {variant: plcql}
  plcql-10k-reward0.1: {variant: plcql, reward_scale: 0.1}
trial: {num_updates: 10000, eval_every: 1000}
