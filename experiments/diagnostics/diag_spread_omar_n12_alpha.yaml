# Why PLCQL falls below random on the 12-agent OMAR task (experiments/
# sampled_spread_omar_n12.yaml): its actors end 50% saturated (|a| > 0.98) where the
# data's actions are 0.2% saturated, and correlate 0.08-0.10 with the data's. The
# counterfactual penalty weighs each agent's term by lambda_i = 1/n, so at n = 12 the
# pull on any one agent's actions is a quarter of the 3-agent one at the same alpha.
# This trial gives it back: alpha 4 = 12/3 (the sampled estimators, seed 0, else the
# comparison's settings).
name: diag_spread_omar_n12_alpha
protocol: small
seeds: [0]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32,
           penalty_agents: 1, actor_agents: 1}
tasks:
  - {task: mpe/spread-omar-n12, quality: medium-replay}
variants:
  plcql-sampled-alpha4: {variant: plcql, alpha: 4.0}
