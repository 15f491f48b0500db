# @package _global_
# NEBP+ trained so that D_Far converges and holds on unseen scenes (not the paper's row; README, "Results on
# the embedded data"): D_Far also sees the detection score and class, its output scales the messages as a
# likelihood ratio, and training runs long enough for D_Far to converge (the unroll makes one optimizer step
# per window: 80 per epoch on the embedded data). With model.networks.use_affinity=false (the false-alarm
# row) validation AMOTA rises and stays up and every seed beats BP on synth_test; with the affinity network
# on, the embedded data shows no gain. model.networks.false_alarm_shape=false keeps the shape feature out of
# D_Far (validation AUC up, held-out AMOTA down on the embedded data).
defaults:
  - nebp_plus

task_name: nebp_plus_heldout
tags: [nebp_plus, heldout]
model:
  networks:
    use_score: true
    use_class: true
    false_alarm_form: likelihood_ratio
  optimizer:
    lr: 1.0e-3
trainer:
  max_epochs: 6
