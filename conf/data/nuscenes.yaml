# Any nuScenes-format data set and any detector's detection-results JSON.
kind: nuscenes
dataroot: ${oc.env:NUSCENES_DATAROOT,null}  # DIR holding <version>/ (the 13 tables) and maps/; set once: export NUSCENES_DATAROOT=DIR
version: ???            # e.g. v1.0-trainval, v1.0-mini
split: ???              # official (val, mini_val, ...) or custom from <dataroot>/<version>/splits.json
detections: ???         # detection-results JSON covering the split
train_split: null       # with train_detections: estimate the BP parameters / train on this split
train_detections: null
test_split: null        # with test_detections: train.py reports the checkpoint selected on `split` on this split
test_detections: null
bev: none               # none | STORE (scripts/export_bev.py, docs/bev-store.md) | DIR of per-sample <sample_token>.npz maps
roi_half_width: 54.0
label_gate: devkit      # the labels' gate: devkit (2 m, the devkit's true-positive distance) | reference (NEBP's clip(max(w, l), 0.6, 2.0) m)
window_length: 8
seed: ${seed}
