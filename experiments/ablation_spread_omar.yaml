# The ablation's spread-omar column again, now that mpe/spread-omar has OMAR's 2-D force
# actions (the paper's CN). With mpe2's five action components the critic extrapolated
# along the three directions the env ignores and every variant's actors ended at
# all-ones, no force (README, Results; experiments/scripts/critic_action_gradient.py);
# that column of experiments/ablation_spread.yaml is kept as the record of it.
name: ablation_spread_omar
protocol: small
seeds: [0, 1, 2, 3, 4]
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql: {variant: plcql}
  fixed-k1: {variant: fixed-k, k: 1}
  k-n: {variant: k-n}
  w1: {variant: plcql-w1}
  plcql-sign-aware: {variant: plcql, bandit_reward: sign-aware}
