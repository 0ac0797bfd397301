# The paper's Table 3 on the SMAX maps (JaxMARL's re-implementation of the four SMAC
# maps; extra [smax]): PLCQL, SPaCQL and CFCQL on CFCQL's four SMAC qualities, five seeds.
# The measure is the win rate over the evaluation battles. Training settings are CFCQL's
# discrete ones (tune_configs/smax_<map>.yaml: lr 1e-3, gamma 0.99, alpha 50).
name: table3_smax
protocol: small
seeds: [0, 1, 2, 3, 4]
training: {alpha: 50.0, critic_lr: 0.001, actor_lr: 0.001, gamma: 0.99, tau: 0.01}
trial: {batch_size: 1024}
tasks:
  - {task: smax/2s3z, quality: medium}
  - {task: smax/2s3z, quality: medium-replay}
  - {task: smax/2s3z, quality: expert}
  - {task: smax/2s3z, quality: mixed}
  - {task: smax/3s_vs_5z, quality: medium}
  - {task: smax/3s_vs_5z, quality: medium-replay}
  - {task: smax/3s_vs_5z, quality: expert}
  - {task: smax/3s_vs_5z, quality: mixed}
  - {task: smax/5m_vs_6m, quality: medium}
  - {task: smax/5m_vs_6m, quality: medium-replay}
  - {task: smax/5m_vs_6m, quality: expert}
  - {task: smax/5m_vs_6m, quality: mixed}
  - {task: smax/6h_vs_8z, quality: medium}
  - {task: smax/6h_vs_8z, quality: medium-replay}
  - {task: smax/6h_vs_8z, quality: expert}
  - {task: smax/6h_vs_8z, quality: mixed}
variants:
  plcql: {variant: plcql}
  spacql: {variant: spacql}
  cfcql: {variant: cfcql}
