# The paper's Table 1 (ablation) on cooperative navigation, medium-replay, on both
# spread tasks: mpe2's reward (negative distances) and OMAR's (mostly positive, the
# paper's CN). Five seeds per cell, the `small` protocol (docs/results.md).
name: ablation_spread
protocol: small
seeds: [0, 1, 2, 3, 4]
tasks:
  - {task: mpe/spread, quality: medium-replay}
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql: {variant: plcql}
  fixed-k1: {variant: fixed-k, k: 1}
  k-n: {variant: k-n}
  w1: {variant: plcql-w1}
  plcql-sign-aware: {variant: plcql, bandit_reward: sign-aware}
