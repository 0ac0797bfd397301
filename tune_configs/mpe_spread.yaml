# mpe/spread (cooperative navigation) with CFCQL's published settings (docs/algorithm.md):
# batch 1024, hidden 64, tau 0.01, gamma 0.95; lr 1e-3 (CFCQL's 0.01 diverges here:
# docs/algorithm.md, "CFCQL's published settings"). CFCQL's alpha per quality:
# random 0.5, medium-replay 1.0, medium 5.0, expert 2.5 (pick with --set alpha=...).
# Usage: python -m plcql_ray.train --config tune_configs/mpe_spread.yaml
task: mpe/spread
quality: random
batch_size: 1024              # minibatch per learner
num_updates: 2500             # the built-in budget (about 5 minutes on 2 CPUs)
eval_every: 500               # updates between evaluations
eval_episodes: 50             # episodes per evaluation
training:
  alpha: 0.5                  # CFCQL's alpha for random data
  critic_lr: 0.001            # CFCQL: 0.01 (with BatchNorm on 1M transitions)
  actor_lr: 0.001
  tau: 0.01
  gamma: 0.95
  critic_hidden: [64, 64]
  actor_hidden: [64, 64]
  compile: auto               # torch.compile the penalty where it measured faster
  penalty_precision: auto     # bf16 penalty matmuls only where native and measured faster
