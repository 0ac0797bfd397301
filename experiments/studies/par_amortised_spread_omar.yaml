# The PAR step amortised (par_every, par_rows, ppo_epochs) on Table 1's cell
# (spread-omar medium-replay, `small`, 5 seeds): PLCQL with Algorithm 1's step (every
# update, every row, 4 epochs) beside the amortised settings the testbed file
# (par_testbed_amortised.yaml) measures, with CFCQL's settings on spread as in
# experiments/paper/ablation_spread_omar.yaml. The cheapest setting whose score stays
# within Algorithm 1's CI here and whose E[k] and value stay within it on the testbed is
# the one the speed figures use.
name: par_amortised_spread_omar
protocol: small
seeds: [0, 1, 2, 3, 4]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32,
           variant: plcql}
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  every-update: {}
  every-4: {par_every: 4}
  rows-256: {par_rows: 256}
  epochs-1: {ppo_epochs: 1}
