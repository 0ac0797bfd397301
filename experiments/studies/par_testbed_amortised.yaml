# The PAR step amortised (par_every, par_rows, ppo_epochs; docs/algorithm.md, "Options
# outside the paper") on the PAR testbed: the chosen rule (coverage-priced, c 0.1,
# warm-up 750) with its PPO step every 4th update, on a quarter of the batch's 128 rows,
# or with one epoch, and every 8th update (the setting whose work meets the speed goal
# at n = 24, docs/performance.md); E[k] per state kind and the value, 10 seeds that compare the
# settings and 10 that confirm the one chosen. The rule with Algorithm 1's step (every
# update, every row, 4 epochs) on the same seeds is par_testbed_confirm.yaml's
# coverage-c0.1-w750 (the same code).
name: par_testbed_amortised
protocol: testbed
seeds:
  chose: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  confirm: [10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
training: {ensemble_size: 4, alpha: 0.0, variant: plcql, bandit_reward: coverage-priced,
           coverage_price: 0.1, par_warmup: 750}
trial: {batch_size: 128}
tasks:
  - {task: toy/par-coverage, quality: coverage}
variants:
  every-4: {par_every: 4}
  rows-32: {par_rows: 32}
  epochs-1: {ppo_epochs: 1}
  every-8: {par_every: 8}
