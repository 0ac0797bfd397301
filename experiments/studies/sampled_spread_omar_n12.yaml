# The scale issue's many-agent learning comparison on OMAR's cooperative navigation with
# 12 agents and 12 landmarks (mpe/spread-omar-n12: OMAR's reward, 2-D force and physics,
# the scripted controller's bundle). The same comparison on mpe2's spread-n12
# (experiments/studies/sampled_spread_n12.yaml) found that neither estimator learns there; that
# task has mpe2's five action components and integration order, the two things that
# broke 3-agent spread-omar. Trained as CFCQL's code trains on MPE (the ablation's
# settings): its input BatchNorm with batch statistics, lr 0.01, the penalty in float32.
name: sampled_spread_omar_n12
protocol: small
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar-n12, quality: medium-replay}
variants:
  plcql-exact: {variant: plcql}
  plcql-sampled: {variant: plcql, penalty_agents: 1, actor_agents: 1}
