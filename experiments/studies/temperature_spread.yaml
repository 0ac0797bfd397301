# Does a larger uncertainty temperature T stop the PAR policy from moving to k = n?
# On spread the bandit weight w = sigmoid(-u_Q T) + 0.5 stays at 0.87-0.96 with T = 1
# (u_Q 0.15-0.53), too close to 1 to outweigh the reward growing with every agent the
# actors replace (docs/results.md). T scales the ensemble's disagreement into w; the
# sweeps search it. PLCQL on spread medium-replay, 3 seeds, the `small` protocol;
# k = n is the ablation's (experiments/paper/ablation_spread.yaml) for comparison.
name: temperature_spread
protocol: small
seeds: [0, 1, 2]
tasks:
  - {task: mpe/spread, quality: medium-replay}
variants:
  plcql-T1: {variant: plcql, temperature: 1.0}
  plcql-T3: {variant: plcql, temperature: 3.0}
  plcql-T10: {variant: plcql, temperature: 10.0}
  plcql-T30: {variant: plcql, temperature: 30.0}
