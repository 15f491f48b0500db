# The embedded default data set: synthetic scenes written in the real nuScenes format, generated on first
# use into .cache/synthetic/<hash> (or $NEBP_DATA_CACHE) and reused afterwards.
kind: synthetic
dataroot: null          # null: the cached embedded data set
version: v1.0-synthetic
split: synth_val        # tracked by eval.py, validated on by train.py
detections: null        # null: <dataroot>/detections/<split>.json
raw_detections: false   # true: the raw detector files <split>_raw.json (500 boxes per sample, low-score tail)
train_split: synth_train # learning split; also the split the BP parameters are estimated from
train_detections: null  # null: <dataroot>/detections/<train_split>.json
test_split: synth_test  # held-out: train.py reports the checkpoint selected on `split` here (null: none)
test_detections: null   # null: <dataroot>/detections/<test_split>.json
bev: synthetic          # synthetic | none | STORE (docs/bev-store.md) | DIR of per-sample <sample_token>.npz maps
roi_half_width: 54.0
label_gate: devkit      # the labels' gate: devkit (2 m, the devkit's true-positive distance) | reference (NEBP's clip(max(w, l), 0.6, 2.0) m)
window_length: 8        # frames per training window
seed: ${seed}
synthetic:               # SyntheticConfig fields (any of them may be set here); a new config is a new cached data set
  seed: 0
  num_train_scenes: 16
  num_val_scenes: 4
  num_test_scenes: 8     # scenes after train and val: adding them leaves those unchanged
  split_streams: false   # true: every split from its own random streams (grow one split, keep the others); other scenes
  write_sweeps: false    # true: also write the LIDAR_TOP sweeps (samples/LIDAR_TOP/*.pcd.bin) for scripts/export_bev.py
  scene_seconds: 20.0
  objects_per_scene: 32.0
  bev_shape_channels: 64   # widths of the rendered BEV maps (feature, heat); the networks' encoder inputs follow
  bev_heat_channels: 32    # heat: C_h // 8 channels per tracking class, as many objectness, the rest background
