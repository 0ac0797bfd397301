# The PAR testbed (docs/par-testbed.md): toy/par-coverage, where the best number of
# replaced agents is known per state (k = 1 in sparse episodes, k = n in covered ones).
# Items 2-4 of "A PAR policy that chooses": the premise (fixed k = 1 against k = n), the
# paper's bandit reward and the sign-aware form at T in {1, 10, 100}, and the
# lower-confidence reward, 10 seeds each, exact values per state kind.
# The learners run without the conservative penalty (alpha 0): only the target differs.
name: par_testbed
protocol: testbed
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
training: {ensemble_size: 4, alpha: 0.0}
trial: {batch_size: 128}
tasks:
  - {task: toy/par-coverage, quality: coverage}
variants:
  fixed-k1: {variant: fixed-k, k: 1}
  k-n: {variant: k-n}
  paper-T1: {variant: plcql, temperature: 1}
  paper-T10: {variant: plcql, temperature: 10}
  paper-T100: {variant: plcql, temperature: 100}
  sign-aware-T1: {variant: plcql, bandit_reward: sign-aware, temperature: 1}
  sign-aware-T10: {variant: plcql, bandit_reward: sign-aware, temperature: 10}
  sign-aware-T100: {variant: plcql, bandit_reward: sign-aware, temperature: 100}
  lower-confidence-b10: {variant: plcql, bandit_reward: lower-confidence, lcb_beta: 10}
  lower-confidence-b30: {variant: plcql, bandit_reward: lower-confidence, lcb_beta: 30}
