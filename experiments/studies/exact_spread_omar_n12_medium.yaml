# The exact terms (penalty_agents = actor_agents = all) on the cells of
# experiments/studies/sampled_spread_omar_n12_medium.yaml: together they are the exact-against-
# sampled comparison on mpe/spread-omar-n12 medium. A trial costs about 1.4 CPU-hours on
# the 2-core AVX2-only EPYC (its first 250 updates took 834 s on one thread, beside other
# jobs), about 3x a sampled one.
name: exact_spread_omar_n12_medium
protocol: small
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar-n12, quality: medium}
variants:
  plcql-exact: {variant: plcql}
