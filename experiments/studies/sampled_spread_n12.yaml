# The scale issue's learning comparison, many-agent half: the exact penalty and actor
# terms against the sampled estimators (one agent per transition) on 12-agent spread,
# medium-replay, 3 seeds. mpe/spread-n12's behaviour is the scripted controller
# (plcql_ray.behaviour.scripted; TD3 did not learn 12 agents), shipped as a bundle.
# The 3-agent half is experiments/studies/sampled_spread.yaml.
name: sampled_spread_n12
protocol: small
seeds: [0, 1, 2]
tasks:
  - {task: mpe/spread-n12, quality: medium-replay}
variants:
  plcql-exact: {variant: plcql}
  plcql-sampled: {variant: plcql, penalty_agents: 1, actor_agents: 1}
