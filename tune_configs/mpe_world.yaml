# mpe/world (mpe2 simple_world_comm_v3; the leader and 3 adversaries learn, 2 good agents
# fixed; heterogeneous action sizes) with CFCQL's settings: batch 1024, hidden 64,
# lr 0.001, tau 0.01, gamma 0.95. CFCQL's alpha: random 0.5, medium-replay 0.5,
# medium 0.32, expert 0.3. Datasets: python -m plcql_ray.data build --task mpe/world.
task: mpe/world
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
