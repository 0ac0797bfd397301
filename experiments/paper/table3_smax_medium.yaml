# Table 3 of the paper on the SMAX maps' medium data: PLCQL, SPaCQL, CFCQL and behaviour
# cloning, 3 seeds, at `small` (the results issue's first pass; experiments/paper/
# table3_smax.yaml has every quality). CFCQL's discrete training settings, as there.
# Where the four maps do not fit one sitting, run `--only task=smax/2s3z|smax/3s_vs_5z`
# first; the rest joins the same output with `--resume --only ...`.
name: table3_smax_medium
protocol: small
seeds: [0, 1, 2]
training: {alpha: 50.0, critic_lr: 0.001, actor_lr: 0.001, gamma: 0.99, tau: 0.01}
trial: {batch_size: 1024}
tasks:
  - {task: smax/2s3z, quality: medium}
  - {task: smax/3s_vs_5z, quality: medium}
  - {task: smax/5m_vs_6m, quality: medium}
  - {task: smax/6h_vs_8z, quality: medium}
variants:
  plcql: {variant: plcql}
  spacql: {variant: spacql}
  cfcql: {variant: cfcql}
  bc: {variant: bc}
