# The ablation's spread-omar column again, now that mpe/spread-omar has OMAR's 2-D force
# actions (the paper's CN). With mpe2's five action components the critic extrapolated
# along the three directions the env ignores and every variant's actors ended at
# all-ones, no force (docs/results.md; experiments/diagnostics/scripts/critic_action_gradient.py);
# that column of experiments/paper/ablation_spread.yaml is kept as the record of it. Then the
# task took OMAR's physics too (the original MPE's integration order: with mpe2's, an
# action reaches the reward a step late, and CFCQL's own code failed on our data as ours
# did); this grid was rerun from scratch on the rebuilt datasets. And it trains as
# CFCQL's code does on MPE: the whole input BatchNorm with batch statistics
# (input_norm: batch; with the dataset's fixed statistics CFCQL's own code collapses
# here as ours did), CFCQL's learning rate 0.01, the penalty in float32.
name: ablation_spread_omar
protocol: small
seeds: [0, 1, 2, 3, 4]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql: {variant: plcql}
  fixed-k1: {variant: fixed-k, k: 1}
  k-n: {variant: k-n}
  w1: {variant: plcql-w1}
  plcql-sign-aware: {variant: plcql, bandit_reward: sign-aware}
