# Which agents, not only how many (docs/par-testbed.md, "which agents"): toy/par-agents
# adds an uneven kind to the testbed, where agents 1..n-1 are covered as in the covered
# kind and agent 0's action is always at one point, so the best target replaces agents
# 1..n-1 and keeps agent 0's logged action. The coverage-priced PAR policy with a
# uniformly random subset (Algorithm 1's) against the same with the subset drawn from the
# PAR policy's agent scores (par_agents: scored; with the default par_score_reg 0.1, and
# without it), beside fixed k = 1, 2 and k = n.
# 10 seeds each; the learners run without the conservative penalty (alpha 0).
name: par_testbed_agents
protocol: testbed
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
training: {ensemble_size: 4, alpha: 0.0}
trial: {batch_size: 128}
tasks:
  - {task: toy/par-agents, quality: coverage}
variants:
  fixed-k1: {variant: fixed-k, k: 1}
  fixed-k2: {variant: fixed-k, k: 2}
  k-n: {variant: k-n}
  coverage-uniform: {variant: plcql, bandit_reward: coverage-priced}
  coverage-scored: {variant: plcql, bandit_reward: coverage-priced, par_agents: scored}
  coverage-scored-reg0: {variant: plcql, bandit_reward: coverage-priced, par_agents: scored,
                         par_score_reg: 0.0}
