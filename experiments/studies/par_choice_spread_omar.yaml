# "A PAR policy that chooses", item 6, on Table 1's cell (spread-omar medium-replay):
# PLCQL with Algorithm 1's reward and with the coverage-priced one (docs/par-testbed.md),
# fixed k = 1, k = n and w = 1, each with the paper's actor and with the
# behaviour-regularised one (actor_bc 0.4), 5 seeds, E[k | s'] beside every score.
# Settings as experiments/paper/ablation_spread_omar.yaml (CFCQL's on spread). The
# coverage price is in the critic's units (the testbed's 0.1); spread's Q values are of
# order 1-10, so a price sweep belongs beside this grid if the reward picks one end.
name: par_choice_spread_omar
protocol: small
seeds: [0, 1, 2, 3, 4]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql: {variant: plcql}
  plcql-coverage: {variant: plcql, bandit_reward: coverage-priced}
  fixed-k1: {variant: fixed-k, k: 1}
  k-n: {variant: k-n}
  w1: {variant: plcql-w1}
  plcql-bc: {variant: plcql, actor_bc: 0.4}
  plcql-coverage-bc: {variant: plcql, bandit_reward: coverage-priced, actor_bc: 0.4}
  fixed-k1-bc: {variant: fixed-k, k: 1, actor_bc: 0.4}
  k-n-bc: {variant: k-n, actor_bc: 0.4}
  w1-bc: {variant: plcql-w1, actor_bc: 0.4}
