# The paper's Table 2 on MPE: PLCQL, SPaCQL and CFCQL on spread (OMAR's reward, the
# paper's CN), tag and world, each of the four qualities, five seeds. CFCQL's alpha per
# task and quality (docs/algorithm.md) is set on each task.
# Every task is CFCQL's own: OMAR's reward, 2-D force actions and integration order
# (mpe/spread-omar, mpe/tag-omar, mpe/world-omar; mpe2's tag and world differ in all
# three, and mpe2's world is another scenario). Each trains as CFCQL's code does: its
# whole input BatchNorm with batch statistics, the penalty in float32 (docs/results.md:
# with fixed statistics CFCQL's own code collapses on spread), and CFCQL's learning
# rate: 0.01 on spread, its default 0.001 on tag and world (CFCQL's main.py).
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
  - {task: mpe/tag-omar, quality: random, training: {alpha: 0.5,
      input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}}
  - {task: mpe/tag-omar, quality: medium-replay, training: {alpha: 0.5,
      input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}}
  - {task: mpe/tag-omar, quality: medium, training: {alpha: 0.6,
      input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}}
  - {task: mpe/tag-omar, quality: expert, training: {alpha: 2.0,
      input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}}
  - {task: mpe/world-omar, quality: random, training: {alpha: 0.5,
      input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}}
  - {task: mpe/world-omar, quality: medium-replay, training: {alpha: 0.5,
      input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}}
  - {task: mpe/world-omar, quality: medium, training: {alpha: 0.32,
      input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}}
  - {task: mpe/world-omar, quality: expert, training: {alpha: 0.3,
      input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}}
variants:
  plcql: {variant: plcql}
  spacql: {variant: spacql}
  cfcql: {variant: cfcql}
