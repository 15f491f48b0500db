# The embedded world at nuScenes scale: 150 validation scenes x 40 samples (the size of nuScenes val) with
# the raw detector files (500 boxes per sample, a 1.3 GB validation file). For the scale benchmark:
#   python eval.py experiment=bp data=synthetic_scale
defaults:
  - synthetic
  - _self_

raw_detections: true
synthetic:
  num_val_scenes: 150
