# @package _global_
# NEBP+ as proposed (paper Table II, last row): affinity and false-alarm coefficients, every feature.
defaults:
  - override /model: nebp_plus

task_name: nebp_plus
tags: [nebp_plus]
