# Is spread-omar's failure the actor step? On the 2-D task PLCQL's actors reach a constant
# corner policy within 250 updates whatever alpha (experiments/diag_spread_omar_alpha.yaml).
# PLCQL, seed 0, the `small` protocol: the actors' learning rate 10x smaller (1e-4).
name: diag_spread_omar_actor
protocol: small
seeds: [0]
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql-actor-lr1e-4: {variant: plcql, actor_lr: 0.0001}
