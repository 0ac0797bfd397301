# Diagnosis of the spread-omar ablation (docs/results.md): there every variant's actors
# ended 100% saturated at the action bounds (tanh at +-1, so its gradient vanishes), the
# same deterministic policy in every variant, hence identical per-seed scores. This
# grid reruns PLCQL and k = n with the actor regulariser on the pre-tanh activation
# (`actor_reg_on: pre-tanh`, which keeps the actors off the bounds) against the
# ablation's own runs (CFCQL's tanh-output regulariser).
name: diag_spread_omar
protocol: small
seeds: [0, 1, 2]
tasks:
  - {task: mpe/spread-omar, quality: medium-replay}
variants:
  plcql-pre-tanh: {variant: plcql, actor_reg_on: pre-tanh}
  k-n-pre-tanh: {variant: k-n, actor_reg_on: pre-tanh}
