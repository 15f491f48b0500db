# @package _global_
# NEBP+ ablation (paper Table II): Only the affinity coefficient. Ablates the NEBP+ of the
# results table (experiment=nebp_plus_heldout: its inputs, 6 epochs at 1e-3).
defaults:
  - nebp_plus_heldout

task_name: ablation_affinity_only
tags: [ablation, affinity_only]
model:
  networks:
    false_alarm: null
