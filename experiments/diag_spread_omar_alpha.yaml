# Is spread-omar's failure the penalty's weight against the TD error? On the 2-D task
# (OMAR's force actions) PLCQL's actors saturate at the corners, with the penalty about a
# quarter of the critic loss (TD 120, penalty 37.6 at alpha 1; 84% on mpe2's spread).
# PLCQL, seed 0, the `small` protocol, alpha 4 and 16 (the ablation's seed 0 is alpha 1).
name: diag_spread_omar_alpha
protocol: small
seeds: [0]
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql-alpha4: {variant: plcql, alpha: 4.0}
  plcql-alpha16: {variant: plcql, alpha: 16.0}
