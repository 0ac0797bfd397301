# The scale issue's learning comparison: the exact penalty and actor terms against the
# sampled estimators (one agent per transition) on spread medium-replay, 3 seeds.
# The 12-agent half (mpe/spread-n12) needs its behaviour bundle first:
#   python -m plcql_ray.data train-behaviour --task mpe/spread-n12 --ship
name: sampled_spread
protocol: small
seeds: [0, 1, 2]
tasks:
  - {task: mpe/spread, quality: medium-replay}
variants:
  plcql-exact: {variant: plcql}
  plcql-sampled: {variant: plcql, penalty_agents: 1, actor_agents: 1}
