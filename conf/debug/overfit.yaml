# @package _global_
defaults:
  - default

trainer:
  max_epochs: 20
  overfit_batches: 1
