# @package _global_
defaults:
  - default

trainer:
  max_epochs: 2
  limit_train_batches: 4
  limit_val_batches: 1
