# mpe/tag (predator-prey, mpe2 simple_tag_v3; 3 predators learn, the prey is fixed) with
# CFCQL's settings (docs/algorithm.md): batch 1024, hidden 64, lr 0.001, tau 0.01, gamma 0.95.
# CFCQL's alpha per quality: random 0.5, medium-replay 0.5, medium 0.6, expert 2.0.
# Datasets: python -m plcql_ray.data build --task mpe/tag (the prey is the shipped frozen policy).
task: mpe/tag
quality: medium-replay
batch_size: 1024
training:
  alpha: 0.5
  critic_lr: 0.001
  actor_lr: 0.001
  tau: 0.01
  gamma: 0.95
  critic_hidden: [64, 64]
  actor_hidden: [64, 64]
