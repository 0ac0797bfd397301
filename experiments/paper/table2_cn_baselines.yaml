# Table 2's CN column (mpe/spread-omar, the four qualities) with every continuous baseline
# of the paper's comparison that has public code (docs/algorithm.md, "Baselines") beside
# PLCQL, CFCQL and SPaCQL, in the same code path: the data, actors, evaluation and seeds
# of experiments/paper/table2_mpe.yaml, CFCQL's alpha per quality, its input BatchNorm
# and learning rate 0.01. Each baseline keeps its own settings where it has them
# (ma-td3bc: TD3+BC's published ones; omar: its actor every critic step).
name: table2_cn_baselines
protocol: small
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar, quality: random, training: {alpha: 0.5}}
  - {task: mpe/spread-omar, quality: medium-replay, training: {alpha: 1.0}}
  - {task: mpe/spread-omar, quality: medium, training: {alpha: 5.0}}
  - {task: mpe/spread-omar, quality: expert, training: {alpha: 2.5}}
variants:
  plcql: {variant: plcql}
  cfcql: {variant: cfcql}
  spacql: {variant: spacql}
  macql: {variant: macql}
  omar: {variant: omar}
  iql: {variant: iql}
  ma-td3bc: {variant: ma-td3bc}
