# Data size at the same budget: the budget study's conservative learners (tag-omar
# expert, the paper protocol's 10,000 critic updates and evaluations every 1,000) on the
# 50,000-transition dataset the small protocol uses instead of the 1M one, so that the
# report beside budget_tag_omar_expert's separates the budget's share of the gap to the
# data from the dataset's size. Settings as budget_tag_omar_expert.yaml.
name: budget_tag_omar_expert_50k
protocol: paper
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}
trial: {dataset_scale: small}
tasks:
  - {task: mpe/tag-omar, quality: expert, training: {alpha: 2.0}}
variants:
  cfcql-bc: {variant: cfcql, actor_bc: 0.4}
  cfcql: {variant: cfcql}
  plcql: {variant: plcql}
