# Table 2's spread-omar rows on their own (the runner has no cell filter, and these are
# the MPE cells that train as CFCQL's code does today: tag and world still have mpe2's
# five action components and integration order). The same cells as in
# experiments/table2_mpe.yaml: PLCQL, SPaCQL and CFCQL, the four qualities, five seeds,
# CFCQL's alpha per quality, its input BatchNorm with batch statistics, lr 0.01, the
# penalty in float32.
name: table2_mpe_spread_omar
protocol: small
seeds: [0, 1, 2, 3, 4]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar, quality: medium-replay, training: {alpha: 1.0}}
  - {task: mpe/spread-omar, quality: medium, training: {alpha: 5.0}}
  - {task: mpe/spread-omar, quality: expert, training: {alpha: 2.5}}
  - {task: mpe/spread-omar, quality: random, training: {alpha: 0.5}}
variants:
  plcql: {variant: plcql}
  spacql: {variant: spacql}
  cfcql: {variant: cfcql}
