# Is the 12-agent failure the actors' step size? On mpe/spread-omar-n12 medium (normalised
# 52.0; behaviour cloning through the same actors scores 32.2) PLCQL with the sampled terms
# ends at -63.2 with 38% of its actors' action components at a bound
# (experiments/studies/sampled_spread_omar_n12_medium.yaml). The actors' learning rate there, 0.01,
# is CFCQL's 3-agent spread value; at n = 12 each actor's gradient comes through a critic
# over 12 agents' actions. This grid lowers it 10x and 100x, 3 seeds, else the same settings.
name: diag_spread_omar_n12_actor_lr
protocol: small
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.01, penalty_precision: float32,
           penalty_agents: 1, actor_agents: 1}
tasks:
  - {task: mpe/spread-omar-n12, quality: medium}
variants:
  plcql-sampled-actor-lr1e-3: {variant: plcql, actor_lr: 0.001}
  plcql-sampled-actor-lr1e-4: {variant: plcql, actor_lr: 0.0001}
