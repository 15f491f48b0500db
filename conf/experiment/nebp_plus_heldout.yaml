# @package _global_
# NEBP+ trained so that D_Far converges and holds on unseen scenes (not the paper's row; docs/results.md,
# Table II): D_Far also sees the detection score and class, its output scales the messages as a
# likelihood ratio, training runs long enough for D_Far to converge (the unroll makes one optimizer step per
# window: 80 per epoch on the embedded data), and the BEV encoder sees each patch channel's max and mean with
# the heat channels aligned to the box's class (encoder.statistics, encoder.heat_class_aligned: both raise D_Far's
# held-out AUC).
defaults:
  - nebp_plus

task_name: nebp_plus_heldout
tags: [nebp_plus, heldout]
model:
  networks:
    encoder:
      statistics: true
      heat_class_aligned: true
    false_alarm:
      inputs: [box, shape, heat, score, class]
      form: likelihood_ratio
  optimizer:
    lr: 1.0e-3
trainer:
  max_epochs: 6
