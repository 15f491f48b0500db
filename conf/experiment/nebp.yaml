# @package _global_
# NEBP (paper Table II, second row): the GNN architecture of Liang & Meyer trained with L_A and L_F, for as long
# and at the rate of the NEBP+ of the results table (experiment=nebp_plus_heldout: 6 epochs at 1e-3).
defaults:
  - override /model: nebp

task_name: nebp
tags: [nebp]
model:
  optimizer:
    lr: 1.0e-3
trainer:
  max_epochs: 6
