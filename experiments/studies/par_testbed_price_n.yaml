# The coverage price as n grows (docs/par-testbed.md, "As n grows"): with the warm-up's
# targets at k = 1 (par_warmup_k: 1, chosen in par_testbed_warmup_k.yaml), the price
# c = 0.2 and 0.3 against that file's c = 0.1, at n = 3 and n = 5, on the same seeds. A
# price is chosen on seeds 0-9 and its figure is its row on seeds 10-19; fixed k = 1 and
# k = n on these seeds are par_testbed_confirm.yaml's (the same code).
name: par_testbed_price_n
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
  coverage-c0.2-w750-k1: {variant: plcql, bandit_reward: coverage-priced, coverage_price: 0.2,
                          par_warmup: 750, par_warmup_k: 1}
  coverage-c0.3-w750-k1: {variant: plcql, bandit_reward: coverage-priced, coverage_price: 0.3,
                          par_warmup: 750, par_warmup_k: 1}
