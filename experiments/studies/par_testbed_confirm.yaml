# The PAR testbed's chosen rule on seeds it was not chosen on (docs/par-testbed.md): the
# coverage-priced reward at c 0.1 and warm-up 750 was picked from par_testbed_candidates
# on seeds 0-9 (n = 3); here it runs again on those seeds and on 10 fresh ones, beside
# fixed k = 1 and k = n on the same seeds, at n = 3 and n = 5. The report gives each set
# of seeds its own rows: quote the 'confirm' rows. At n = 5 no seed chose anything: every
# row there is out of sample.
name: par_testbed_confirm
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
  coverage-c0.1-w750: {variant: plcql, bandit_reward: coverage-priced, coverage_price: 0.1,
                       par_warmup: 750}
  fixed-k1: {variant: fixed-k, k: 1}
  k-n: {variant: k-n}
