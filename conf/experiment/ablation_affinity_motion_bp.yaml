# @package _global_
# NEBP+ ablation (paper Table II): Only affinity coefficient with motion and BP features. Ablates the NEBP+ of the
# results table (experiment=nebp_plus_heldout: its inputs, 6 epochs at 1e-3).
defaults:
  - nebp_plus_heldout

task_name: ablation_affinity_motion_bp
tags: [ablation, affinity_motion_bp]
model:
  networks:
    encoder: null             # no shape and heat features: no BEV encoder
    affinity:
      features: [motion, bp]
    false_alarm: null
