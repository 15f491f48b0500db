# @package _global_
# One training window and one validation scene, no checkpoints written (Lightning's fast_dev_run).
defaults:
  - default

trainer:
  fast_dev_run: true
callbacks: null
