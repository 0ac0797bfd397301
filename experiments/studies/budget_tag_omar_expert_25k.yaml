# The budget study's learners with the paper's actor, run on to 25,000 critic updates
# (CFCQL's world budget) on tag-omar expert: at 10,000 updates CFCQL and PLCQL end at
# 85% of the data while their evaluations still rise (budget_tag_omar_expert's curves),
# so this tells a budget shortfall from a limit of the actor. Settings as
# budget_tag_omar_expert.yaml; an evaluation every 2,500 updates.
name: budget_tag_omar_expert_25k
protocol: paper
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}
trial: {num_updates: 25000, eval_every: 2500}
tasks:
  - {task: mpe/tag-omar, quality: expert, training: {alpha: 2.0}}
variants:
  cfcql: {variant: cfcql}
  plcql: {variant: plcql}
