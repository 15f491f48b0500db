# @package _global_
# NEBP+ with the false-alarm network made to hold on scenes it never saw (not the paper's row; README,
# "Results on the embedded data"): D_Far sees heat, score and class but not the shape feature (a shape
# signature identifies an object: a per-measurement classifier memorises the training split's objects),
# its output scales the messages as a likelihood ratio, and it trains long enough to converge (the unroll
# makes one optimizer step per window). The affinity network keeps every feature.
defaults:
  - nebp_plus

task_name: nebp_plus_heldout
tags: [nebp_plus, heldout]
model:
  networks:
    false_alarm_shape: false
    use_score: true
    use_class: true
    false_alarm_form: likelihood_ratio
  optimizer:
    lr: 1.0e-3
trainer:
  max_epochs: 6
