# One CUDA device: the networks and the tracker (it follows the module's device) run on it, as do the
# validation and the held-out report; the frames are built on the host. On a machine without a CUDA device
# train.py stops with one line before reading any data (trainer=cpu trains on the CPU).
defaults:
  - cpu
accelerator: gpu
devices: 1
