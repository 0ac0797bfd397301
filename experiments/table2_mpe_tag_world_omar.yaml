# Table 2's tag and world rows on their own, on CFCQL's own tasks (mpe/tag-omar,
# mpe/world-omar: OMAR's rules, 2-D force and integration order). The same cells as in
# experiments/table2_mpe.yaml (a test keeps them equal): PLCQL, SPaCQL and CFCQL, the
# four qualities, five seeds, CFCQL's alpha per task and quality, its input BatchNorm
# with batch statistics, its lr 0.001 on these tasks, the penalty in float32. The grid
# runs seed by seed, and within a seed in this order: medium-replay first (the paper's
# headline data), then medium, expert, random, so a run stopped part way has those.
name: table2_mpe_tag_world_omar
protocol: small
seeds: [0, 1, 2, 3, 4]
training: {input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}
tasks:
  - {task: mpe/tag-omar, quality: medium-replay, training: {alpha: 0.5}}
  - {task: mpe/world-omar, quality: medium-replay, training: {alpha: 0.5}}
  - {task: mpe/tag-omar, quality: medium, training: {alpha: 0.6}}
  - {task: mpe/world-omar, quality: medium, training: {alpha: 0.32}}
  - {task: mpe/tag-omar, quality: expert, training: {alpha: 2.0}}
  - {task: mpe/world-omar, quality: expert, training: {alpha: 0.3}}
  - {task: mpe/tag-omar, quality: random, training: {alpha: 0.5}}
  - {task: mpe/world-omar, quality: random, training: {alpha: 0.5}}
variants:
  plcql: {variant: plcql}
  spacql: {variant: spacql}
  cfcql: {variant: cfcql}
