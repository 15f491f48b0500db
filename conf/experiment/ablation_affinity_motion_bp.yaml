# @package _global_
# NEBP+ ablation (paper Table II): Only affinity coefficient with motion and BP features. Ablates the NEBP+ of the
# results table (experiment=nebp_plus_heldout: its inputs, 6 epochs at 1e-3).
defaults:
  - nebp_plus_heldout

task_name: ablation_affinity_motion_bp
tags: [ablation, affinity_motion_bp]
model:
  networks:
    use_false_alarm: false
    use_box: false
    use_shape: false
    use_heat: false
