# The exact terms (penalty_agents = actor_agents = all) against the sampled ones (m = 1)
# where a PLCQL-family learner learns a 12-agent task: mpe/spread-omar-n12 medium with the
# behaviour-regularised actor (actor_bc 0.4). The sampled cells are
# experiments/diagnostics/diag_spread_omar_n12_bc.yaml (47.6 +- 0.3); everything else is the same
# (small protocol, 3 seeds, BatchNorm input, critic lr 0.01, actor lr 0.001). An exact
# update costs about 7x a sampled one at n = 12 (docs/scaling_epyc.json: 793 against
# 118 ms at 2 threads), so a trial is about an hour of one CPU on the 2-core EPYC.
# Run December 18: seeds 0 and 1 on commit 4958f2a (3,970-5,519 s each, beside the other
# and other jobs), seed 2 on d324fe9, which computes the critic's state block once (the
# same math; 2,016 s). 47.6 +- 0.1 (docs/results/studies/exact_spread_omar_n12_bc.md).
name: exact_spread_omar_n12_bc
protocol: small
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.01, actor_lr: 0.001, penalty_precision: float32}
tasks:
  - {task: mpe/spread-omar-n12, quality: medium}
variants:
  plcql-exact-bc0.4: {variant: plcql, actor_bc: 0.4}
