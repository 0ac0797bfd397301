# The reward forms tried on the PAR testbed beside par_testbed.yaml's (docs/par-testbed.md):
# the coverage-priced reward (the ensemble mean less a price for the target's distance
# from the data, measured by a coverage model) at three prices and three warm-ups of the
# PAR policy; the lower-confidence reward at other beta, with a larger ensemble and with
# a bootstrapped one; and Algorithm 1's reward with a PAR entropy bonus. 10 seeds each.
name: par_testbed_candidates
protocol: testbed
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
training: {ensemble_size: 4, alpha: 0.0}
trial: {batch_size: 128}
tasks:
  - {task: toy/par-coverage, quality: coverage}
variants:
  coverage-c0.1-w500: {variant: plcql, bandit_reward: coverage-priced, coverage_price: 0.1,
                       par_warmup: 500}
  coverage-c0.1-w750: {variant: plcql, bandit_reward: coverage-priced, coverage_price: 0.1,
                       par_warmup: 750}
  coverage-c0.1-w1000: {variant: plcql, bandit_reward: coverage-priced, coverage_price: 0.1,
                        par_warmup: 1000}
  coverage-c0.05-w750: {variant: plcql, bandit_reward: coverage-priced, coverage_price: 0.05,
                        par_warmup: 750}
  coverage-c0.2-w750: {variant: plcql, bandit_reward: coverage-priced, coverage_price: 0.2,
                       par_warmup: 750}
  coverage-c0.1-w0: {variant: plcql, bandit_reward: coverage-priced, coverage_price: 0.1,
                     par_warmup: 0}
  lower-confidence-b3: {variant: plcql, bandit_reward: lower-confidence, lcb_beta: 3}
  lower-confidence-b20: {variant: plcql, bandit_reward: lower-confidence, lcb_beta: 20}
  lower-confidence-b10-E10: {variant: plcql, bandit_reward: lower-confidence, lcb_beta: 10,
                             ensemble_size: 10}
  lower-confidence-b10-bootstrap: {variant: plcql, bandit_reward: lower-confidence,
                                   lcb_beta: 10, critic_bootstrap: 0.5}
  paper-entropy: {variant: plcql, par_entropy: 0.05}
