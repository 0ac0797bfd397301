# The reference learners at the small protocol on every Table 2 MPE cell already run
# (experiments/paper/table2_mpe_tag_world_omar.yaml: tag-omar and world-omar, four
# qualities, its settings and CFCQL's alpha per cell): behaviour cloning, MA-TD3+BC, and
# CFCQL and PLCQL with the behaviour-regularised actor (actor_bc 0.4). Do any of them
# reach the data at 1,500 updates? The good qualities come first: a partial run answers
# for them.
name: references_tag_world_omar
protocol: small
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}
tasks:
  - {task: mpe/tag-omar, quality: expert, training: {alpha: 2.0}}
  - {task: mpe/world-omar, quality: expert, training: {alpha: 0.3}}
  - {task: mpe/tag-omar, quality: medium, training: {alpha: 0.6}}
  - {task: mpe/world-omar, quality: medium, training: {alpha: 0.32}}
  - {task: mpe/tag-omar, quality: medium-replay, training: {alpha: 0.5}}
  - {task: mpe/world-omar, quality: medium-replay, training: {alpha: 0.5}}
  - {task: mpe/tag-omar, quality: random, training: {alpha: 0.5}}
  - {task: mpe/world-omar, quality: random, training: {alpha: 0.5}}
variants:
  bc: {variant: bc}
  ma-td3bc: {variant: ma-td3bc-cfcql}  # CFCQL's settings, as these results were made
  cfcql-bc: {variant: cfcql, actor_bc: 0.4}
  plcql-bc: {variant: plcql, actor_bc: 0.4}
