# mamujoco/halfcheetah-2x3 (gymnasium-robotics mamujoco_v1, 1000-step episodes) with
# CFCQL's settings: batch 256, hidden 256, lr 3e-4, tau 0.005; gamma 0.99 (CFCQL's code
# uses 0.95; we default 0.99 for 1000-step episodes). Penalty samples: uniform plus
# policy samples at o and o' (CFCQL's MaMuJoCo scheme). CFCQL's alpha: random 0.1,
# medium-replay 0.4, medium 1.0, expert 1.7. Datasets: python -m plcql_ray.data build --task
# mamujoco/halfcheetah-2x3 (50 episodes of 1000 steps per quality at --scale small).
task: mamujoco/halfcheetah-2x3
quality: medium-replay
batch_size: 256
training:
  alpha: 0.4
  critic_lr: 0.0003
  actor_lr: 0.0003
  tau: 0.005
  gamma: 0.99
  critic_hidden: [256, 256]
  actor_hidden: [256, 256]
  cql_sampling: uniform+policy
