# @package _global_
defaults:
  - default

trainer:
  max_epochs: 1
  profiler: simple
