# Every PLCQL algorithm default, one comment per key.
# This file and plcql_ray/core/config.py:CoreConfig agree field for field
# (tests/test_tune_configs.py checks it). Defaults follow CFCQL's MPE spread settings.
training:
  variant: plcql  # one of VARIANTS (core/methods.py); baselines set some fields themselves
  k: null  # fixed-k only: agents replaced per transition (1..n)
  ensemble_size: null  # Q members E; None -> 10 (2 for cfcql, its twin Q)
  critic_hidden: [64, 64]  # Q-ensemble hidden widths
  actor_hidden: [64, 64]  # per-agent actor hidden widths
  par_hidden: [64, 64]  # PAR policy and value baseline hidden widths
  share_actor: false  # one actor for all agents with an agent-id input
  gamma: 0.95  # discount
  tau: 0.01  # Polyak rate of target critic and target actors
  critic_lr: 0.001  # Adam learning rate of the Q ensemble (CFCQL: 0.01 on spread)
  actor_lr: 0.001  # Adam learning rate of the actors (CFCQL: 0.01 on spread)
  target_noise: 0.05  # target-policy smoothing sigma (fraction of half-range)
  target_noise_clip: 0.1  # clip of that noise (same units)
  policy_delay: 5  # critic updates per actor update (CFCQL's ca_ratio: a round)
  target_update: with-actor  # critic targets move "with-actor" (CFCQL) or "every-step"
  actor_reg: 0.001  # actor regulariser: weight x sum_i mean(tanh output_i^2) (CFCQL)
  actor_reg_on: tanh  # "tanh": CFCQL's (bounded); "pre-tanh": unbounded, no saturation
  actor_entropy: 0.01  # discrete actors: entropy bonus beta
  actor_bc: null  # behaviour-regularised actor (TD3+BC's, alpha = 1 / actor_bc); 0: the paper's; null: the variant's (0; ma-td3bc 0.4)
  critic_bootstrap: 0.0  # each Q member's TD loss on its own Bernoulli(p) share of the batch; 0: every row (Algorithm 1)
  max_grad_norm: 0.5  # clip critic (ensemble) and each actor's grad norm
  input_norm: dataset  # "dataset": fixed mean/std of states, obs, actions; "none"
  reward_scale: null  # training reward x this; None: the task's CFCQL scale
  state_source: null  # critic state "obs" (concatenated) or "env"; None: task's
  alpha: 1.0  # weight of the penalty xi_c
  cql_samples: 10  # M samples per agent and sampling scheme (continuous)
  cql_sampling: uniform  # "uniform" (MPE) or "uniform+policy" (MaMuJoCo, 3M samples)
  cql_policy_noise: 0.2  # std of the Gaussian around policy samples (uniform+policy)
  penalty_form: logsumexp  # "logsumexp" (CFCQL) or "expectation" (eq. 5)
  lse_temperature: 1.0  # temperature of the logsumexp
  cf_weights: null  # lambda_i per agent; None -> uniform 1/n
  omar_coe: 1.0  # omar: weight of the imitation of the best action found (1 - omar_coe on -Q_1)
  omar_iters: 3  # omar: rounds of the search (sample, reweight, refit)
  omar_samples: 10  # omar: actions sampled per agent and transition in each round
  omar_sigma: 2.0  # omar: the search's first standard deviation (tanh scale)
  awr_beta: 3.0  # awac, iql: inverse temperature of the advantage weights exp(beta A)
  iql_expectile: 0.7  # iql: the expectile of Q that V(s) fits (0.5: the mean)
  maicq_hidden: [256, 256]  # maicq: the agents' utility network (ICQ's)
  mixer_embed: 32  # maicq: the QMIX mixer's width (ICQ's)
  maicq_critic_beta: 1000.0  # maicq: the batch softmax's temperature in the critic's target
  maicq_actor_beta: 0.1  # maicq: the same in the actors' weights
  maicq_target_every: 600  # maicq: critic steps between hard target copies
  temperature: 1.0  # T in w = sigmoid(-u_Q T) + 0.5 (CQL's LSE one: lse_temperature)
  bandit_reward: paper  # "paper": w Q_1; "sign-aware": Q_1 - |Q_1| (1 - w); "lower-confidence": mean_E Q - lcb_beta std_E Q; "coverage-priced": mean_E Q - coverage_price x novelty
  lcb_beta: 30.0  # lower-confidence only: ensemble standard deviations subtracted
  coverage_price: 0.1  # coverage-priced only: value per unit of relative novelty
  par_warmup: null  # updates before the PAR policy's first PPO step; null: 0, or 750 under coverage-priced
  par_warmup_k: 0  # the k every target draws during the warm-up (0: pi_par's near-uniform draw)
  par_start_k1: 0.0  # pi_par's start: the share of k = 1 (0: close to uniform over k)
  par_agents: uniform  # which agents a'(k) replaces: uniform (Algorithm 1) or scored (a Plackett-Luce draw over the PAR policy's agent scores)
  par_score_reg: 0.1  # scored only: weight of the agent scores' variance in the PAR loss
  par_lr: 0.0003  # Adam learning rate of PAR policy and value baseline
  ppo_clip: 0.2  # PPO clip epsilon
  ppo_epochs: 4  # PPO passes over each batch
  par_entropy: 0.0  # entropy bonus of the PAR policy
  normalize_advantage: true  # batch-normalise the bandit advantage
  par_every: 1  # the PAR step after every par_every-th critic update (1: every update, Algorithm 1)
  par_rows: 0  # rows of the batch the PAR step uses, drawn at random (0: every row, Algorithm 1)
  penalty_agents: all  # penalty over every agent, or m sampled per transition
  actor_agents: all  # actor loss over every agent, or m sampled per transition
  penalty_chunk: 0  # transitions per penalty chunk; 0 -> auto (CPU: cache-sized)
  penalty_precision: float32  # "auto" (bf16 where native and faster), float32, bfloat16
  compile: false  # torch.compile the penalty: true, false or "auto" (where faster)
  implementation: fast  # "fast": the speed package (core/speed); "plain": Algorithm 1 on autograd (core/algorithm.py)
