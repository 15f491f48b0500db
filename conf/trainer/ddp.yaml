# Multi-process data-parallel training on CPU (gloo): scenes are split across ranks, the ranks' tracking
# results are gathered before one devkit evaluation.
defaults:
  - cpu
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
  find_unused_parameters: false
accelerator: cpu
devices: 2
