# Table 1's spread-omar cell (medium-replay) at the paper's budget (protocol paper) with
# the paper's baselines beside PLCQL and its ablations, 3 seeds; trained as
# experiments/paper/ablation_spread_omar.yaml trains (CFCQL's input BatchNorm, learning
# rate 0.01, the penalty in float32).
name: table1_spread_omar_baselines
protocol: paper
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql: {variant: plcql}
  fixed-k1: {variant: fixed-k, k: 1}
  k-n: {variant: k-n}
  w1: {variant: plcql-w1}
  cfcql: {variant: cfcql}
  spacql: {variant: spacql}
  macql: {variant: macql}
  omar: {variant: omar}
  iql: {variant: iql}
  ma-td3bc: {variant: ma-td3bc}
