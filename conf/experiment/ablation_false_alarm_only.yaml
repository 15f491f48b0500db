# @package _global_
# NEBP+ ablation (paper Table II): Only the false-alarm rejection coefficient. Ablates the NEBP+ of the
# results table (experiment=nebp_plus_heldout: its inputs, 6 epochs at 1e-3).
defaults:
  - nebp_plus_heldout

task_name: ablation_false_alarm_only
tags: [ablation, false_alarm_only]
model:
  networks:
    affinity: null
