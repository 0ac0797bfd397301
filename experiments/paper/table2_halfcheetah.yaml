# The paper's Table 2 on MaMuJoCo HalfCheetah 2x3: PLCQL, SPaCQL and CFCQL, each of the
# four qualities, five seeds (10 evaluation episodes of 1000 steps each);
# CFCQL's alpha per quality on each task.
name: table2_halfcheetah
protocol: small
seeds: [0, 1, 2, 3, 4]
tasks:
  - {task: mamujoco/halfcheetah-2x3, quality: random, training: {alpha: 0.1}}
  - {task: mamujoco/halfcheetah-2x3, quality: medium-replay, training: {alpha: 0.4}}
  - {task: mamujoco/halfcheetah-2x3, quality: medium, training: {alpha: 1.0}}
  - {task: mamujoco/halfcheetah-2x3, quality: expert, training: {alpha: 1.7}}
variants:
  plcql: {variant: plcql}
  spacql: {variant: spacql}
  cfcql: {variant: cfcql}
training:                        # CFCQL's MaMuJoCo settings (tune_configs/mamujoco_halfcheetah_2x3.yaml)
  critic_lr: 0.0003
  actor_lr: 0.0003
  tau: 0.005
  gamma: 0.99
  critic_hidden: [256, 256]
  actor_hidden: [256, 256]
  cql_sampling: uniform+policy
trial:
  batch_size: 256
