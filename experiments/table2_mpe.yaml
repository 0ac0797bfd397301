# The paper's Table 2 on MPE: PLCQL, SPaCQL and CFCQL on spread (OMAR's reward, the
# paper's CN), tag and world, each of the four qualities, five seeds. CFCQL's alpha per
# task and quality (ALGORITHM.md) is set on each task.
# spread-omar trains as CFCQL's code does there: its whole input BatchNorm with batch
# statistics, lr 0.01, the penalty in float32 (README, Results: with fixed statistics
# CFCQL's own code collapses on it). tag and world keep the defaults until they have
# OMAR's actions and physics too.
name: table2_mpe
protocol: small
seeds: [0, 1, 2, 3, 4]
tasks:
  - {task: mpe/spread-omar, quality: random, training: {alpha: 0.5,
      input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}}
  - {task: mpe/spread-omar, quality: medium-replay, training: {alpha: 1.0,
      input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}}
  - {task: mpe/spread-omar, quality: medium, training: {alpha: 5.0,
      input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}}
  - {task: mpe/spread-omar, quality: expert, training: {alpha: 2.5,
      input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}}
  - {task: mpe/tag, quality: random, training: {alpha: 0.5}}
  - {task: mpe/tag, quality: medium-replay, training: {alpha: 0.5}}
  - {task: mpe/tag, quality: medium, training: {alpha: 0.6}}
  - {task: mpe/tag, quality: expert, training: {alpha: 2.0}}
  - {task: mpe/world, quality: random, training: {alpha: 0.5}}
  - {task: mpe/world, quality: medium-replay, training: {alpha: 0.5}}
  - {task: mpe/world, quality: medium, training: {alpha: 0.32}}
  - {task: mpe/world, quality: expert, training: {alpha: 0.3}}
variants:
  plcql: {variant: plcql}
  spacql: {variant: spacql}
  cfcql: {variant: cfcql}
