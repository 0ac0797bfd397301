# The 2s3z column of the paper's Table 1 (ablation) on SMAX 2s3z medium (extra [smax]):
# PLCQL, fixed k = 1, k = n, w = 1 and the sign-aware and coverage-priced bandit rewards,
# five seeds, the `small` protocol; the measure is the win rate. CFCQL's discrete training
# settings.
name: ablation_2s3z
protocol: small
seeds: [0, 1, 2, 3, 4]
training: {alpha: 50.0, critic_lr: 0.001, actor_lr: 0.001, gamma: 0.99, tau: 0.01}
trial: {batch_size: 1024}
tasks:
  - {task: smax/2s3z, quality: medium}
variants:
  plcql: {variant: plcql}
  fixed-k1: {variant: fixed-k, k: 1}
  k-n: {variant: k-n}
  w1: {variant: plcql-w1}
  plcql-sign-aware: {variant: plcql, bandit_reward: sign-aware}
  plcql-coverage-priced: {variant: plcql, bandit_reward: coverage-priced}
