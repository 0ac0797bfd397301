# Does a behaviour-regularised actor learn the 12-agent task? On mpe/spread-omar-n12
# medium (normalised 52.0; behaviour cloning through the same actors scores 32.2) PLCQL's
# actors drift away from the data whatever their learning rate
# (experiments/diagnostics/diag_spread_omar_n12_actor_lr.yaml). `actor_bc` is not the paper's
# Algorithm 1: TD3+BC's actor (Fujimoto & Gu 2021) on PLCQL's critic, -Q_1 / mean|Q_1| +
# actor_bc x the squared distance to the data's actions, with actor_bc = 0.4 (TD3+BC's
# alpha 2.5). The actors' learning rate 0.001 (CoreConfig's default), so the comparison
# is this grid's lr-1e-3 cells; 3 seeds, the sampled terms, else the medium grid's settings.
name: diag_spread_omar_n12_bc
protocol: small
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.001, penalty_precision: float32,
           penalty_agents: 1, actor_agents: 1}
tasks:
  - {task: mpe/spread-omar-n12, quality: medium}
variants:
  plcql-sampled-bc0.4: {variant: plcql, actor_bc: 0.4}
