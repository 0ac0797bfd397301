# The 12-agent learning check on the bundle's second quality: PLCQL with the sampled
# estimators (penalty_agents = actor_agents = 1, what a 12-agent user runs) on
# mpe/spread-omar-n12 *medium* (the scripted controller's medium snapshot, normalised
# 52.0). On medium-replay (normalised 30.0, experiments/studies/sampled_spread_omar_n12.yaml) both
# estimators end below random. Medium data is one consistent behaviour, so staying near it
# is enough to score near 52: does PLCQL learn at n = 12 on it? The exact terms on the same
# cells are experiments/studies/exact_spread_omar_n12_medium.yaml (about 1.4 CPU-hours a trial on
# the AVX2-only EPYC, so not run beside this one). The medium-replay comparison's settings.
name: sampled_spread_omar_n12_medium
protocol: small
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.01, penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar-n12, quality: medium}
variants:
  plcql-sampled: {variant: plcql, penalty_agents: 1, actor_agents: 1}
