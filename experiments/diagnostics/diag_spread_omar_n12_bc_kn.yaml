# The behaviour-regularised actor's baseline on the 12-agent medium task: the same actor
# (actor_bc 0.4, experiments/diagnostics/diag_spread_omar_n12_bc.yaml) on k = n, the full joint
# replacement (CFCQL's target, no PAR policy), so the comparison is PLCQL's target and
# nothing else. 3 seeds, the sampled terms, the same settings as that grid.
name: diag_spread_omar_n12_bc_kn
protocol: small
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.001, penalty_precision: float32,
           penalty_agents: 1, actor_agents: 1}
tasks:
  - {task: mpe/spread-omar-n12, quality: medium}
variants:
  k-n-sampled-bc0.4: {variant: k-n, actor_bc: 0.4}
