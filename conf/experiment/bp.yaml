# @package _global_
# Model-based BP tracker, no networks (paper Table II, row "BP").
defaults:
  - override /tracker: particle

task_name: bp
tags: [bp]
