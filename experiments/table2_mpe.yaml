# The paper's Table 2 on MPE: PLCQL, SPaCQL and CFCQL on spread (OMAR's reward, the
# paper's CN), tag and world, each of the four qualities, five seeds. CFCQL's alpha per
# task and quality (ALGORITHM.md) is set on each task.
name: table2_mpe
protocol: small
seeds: [0, 1, 2, 3, 4]
tasks:
  - {task: mpe/spread-omar, quality: random, training: {alpha: 0.5}}
  - {task: mpe/spread-omar, quality: medium-replay, training: {alpha: 1.0}}
  - {task: mpe/spread-omar, quality: medium, training: {alpha: 5.0}}
  - {task: mpe/spread-omar, quality: expert, training: {alpha: 2.5}}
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
