# @package _global_
# NEBP+ ablation (paper Table II): Only affinity coefficient with shape (and heat) and BP features. Ablates the NEBP+ of the
# results table (experiment=nebp_plus_heldout: its inputs, 6 epochs at 1e-3).
defaults:
  - nebp_plus_heldout

task_name: ablation_affinity_shape_bp
tags: [ablation, affinity_shape_bp]
model:
  networks:
    affinity:
      features: [shape, heat, bp]
    false_alarm: null
