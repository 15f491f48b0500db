# The embedded world with a held-out protocol that learning can hold on (docs/results.md, "The held-out
# protocol"): every split from its own random streams, 64 training scenes (the default has 16), 16 validation
# scenes to select the checkpoint on and 256 test scenes that no recipe of this project was chosen on. Evaluate
# with the fast evaluator (256 scenes take the devkit many minutes):
#   python train.py experiment=nebp_plus_heldout data=synthetic_heldout eval.fast=true
defaults:
  - synthetic
  - _self_

synthetic:
  split_streams: true
  num_train_scenes: 64
  num_val_scenes: 16
  num_test_scenes: 256
