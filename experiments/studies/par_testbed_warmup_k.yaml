# Why the chosen rule fails at n = 5, and a warm-up that may not (docs/par-testbed.md,
# "As n grows"): the coverage-priced reward with the warm-up's targets at a fixed k = 1
# (par_warmup_k: 1: no joint deviation reaches the start's critic before the coverage
# model can price it) in place of pi_par's near-uniform draw, at n = 3 and n = 5, on the
# seeds of par_testbed_confirm.yaml, whose report has today's rule, fixed k = 1 and k = n
# on the same seeds (the same code for those three). Seeds 0-9 compare it with today's
# rule; its figure is its row on seeds 10-19. pi_par's start with 0.8 on k = 1
# (par_start_k1), alone and with the k = 1 warm-up, keeps the first draws after the
# warm-up near the data.
name: par_testbed_warmup_k
protocol: testbed
seeds:
  chose: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  confirm: [10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
training: {ensemble_size: 4, alpha: 0.0}
trial: {batch_size: 128}
tasks:
  - {task: toy/par-coverage, quality: coverage}
  - {task: toy/par-coverage-n5, quality: coverage}
variants:
  coverage-w750-k1: {variant: plcql, bandit_reward: coverage-priced, coverage_price: 0.1,
                     par_warmup: 750, par_warmup_k: 1}
  coverage-w750-start0.8: {variant: plcql, bandit_reward: coverage-priced, coverage_price: 0.1,
                           par_warmup: 750, par_start_k1: 0.8}
  coverage-w750-k1-start0.8: {variant: plcql, bandit_reward: coverage-priced,
                              coverage_price: 0.1, par_warmup: 750, par_warmup_k: 1,
                              par_start_k1: 0.8}
