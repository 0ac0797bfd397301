# smax/2s3z (JaxMARL's SMAX, the SMAC map re-implemented in JAX; extra [smax]) with the
# settings of CFCQL's discrete (SMAC) code, thu-rllab/CFCQL discrete/src/config (recorded
# in docs/algorithm.md): Adam lr 1e-3, gamma 0.99, the counterfactual penalty's global alpha
# 50 (its per-map command lists sweep 0.5, 5, 50 and 200).
# What differs, because our learners differ: CFCQL trains QMIX-style GRU agents on
# batches of 128 whole episodes with a hard target copy every 200 episodes; ours are MLP
# actors and a centralised Q ensemble on transitions, so the batch is 1024 transitions
# (about 128 episodes' worth at SMAX's 10-50 steps) and targets move by Polyak averaging.
# Usage: python -m plcql_ray.train --config tune_configs/smax_2s3z.yaml
# (datasets need the map's shipped behaviour policies: python -m plcql_ray.data list)
task: smax/2s3z
quality: medium
batch_size: 1024
training:
  alpha: 50.0                 # CFCQL's global_cql_alpha
  critic_lr: 0.001
  actor_lr: 0.001
  gamma: 0.99
  tau: 0.01
  critic_hidden: [64, 64]
  actor_hidden: [64, 64]
  compile: auto
  penalty_precision: auto
