# The budget study on the cell with the largest gap (tag-omar expert): at CFCQL's budget
# (the paper protocol: 10,000 critic updates, the 1M-transition dataset, an evaluation
# every 1,000 updates), does any learner reach its data, and is it the budget or the
# actor that holds the conservative learners back? The references say what the data
# allows: behaviour cloning (bc) and MA-TD3+BC (ma-td3bc, TD3+BC's alpha 2.5). The
# table2_mpe_tag_world_omar settings otherwise: CFCQL's alpha 2.0 for expert tag, input
# BatchNorm with batch statistics, lr 0.001.
name: budget_tag_omar_expert
protocol: paper
seeds: [0, 1, 2]
training: {input_norm: batch, critic_lr: 0.001, actor_lr: 0.001, penalty_precision: float32}
tasks:
  - {task: mpe/tag-omar, quality: expert, training: {alpha: 2.0}}
variants:
  bc: {variant: bc}
  ma-td3bc: {variant: ma-td3bc-cfcql}  # CFCQL's settings, as these results were made
  cfcql-bc: {variant: cfcql, actor_bc: 0.4}
  cfcql: {variant: cfcql}
  plcql: {variant: plcql}
