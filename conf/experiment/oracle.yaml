# @package _global_
# The oracle ceiling of NEBP+ (eval.py only, no checkpoint): f_omega and f_rho from the split's annotations,
# with the labels training uses, in place of the networks. oracle_false_alarm / oracle_affinity keep one.
task_name: oracle
tags: [oracle]
oracle:
  false_alarm: true       # f_omega = 1 for an object-originated detection, 0 for a false alarm
  affinity: true          # f_rho = affinity_value for the true PO-measurement pair, 0 (off) otherwise
  affinity_value: 10.0    # beta_hat <= 1: the true pair dominates its row (100 overrides the rest: docs/results.md)
  false_alarm_auc: null    # null: the exact f_omega; A in (0.5, 1): the likelihood ratio of a noisy evidence of ROC AUC A (oracle.py)
