# Follow-up of experiments/diag_spread_omar.yaml: a regulariser 100x CFCQL's (0.1
# instead of 1e-3), on the tanh output and on the pre-tanh activation, PLCQL, seed 0:
# does a stronger pull off the bounds unsaturate the spread-omar actors?
name: diag_spread_omar_reg
protocol: small
seeds: [0]
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql-reg0.1-tanh: {variant: plcql, actor_reg: 0.1}
  plcql-reg0.1-pre-tanh: {variant: plcql, actor_reg: 0.1, actor_reg_on: pre-tanh}
