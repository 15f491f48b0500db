# @package _global_
# NEBP+ for detections without BEV maps (a detector's nuScenes detection JSON as it comes; not the paper's row;
# docs/results.md, Table II): the paper's recipe with the motion, box and BP features,
# BP's measurement noise as the estimated scale mixture (displaced boxes), and the clutter network D_Clu with
# the cross-class proximity (boxes reported as the wrong class lie on their object's PO of the right class).
# Its held-out figure (docs/results.md) comes from:
#   python train.py experiment=nebp_plus_nobev data=synthetic_heldout eval.fast=true
defaults:
  - nebp_plus
  - override /model/networks/clutter: intensity

task_name: nebp_plus_nobev
tags: [nebp_plus, nobev]
data:
  bev: none
tracker:
  estimate_outliers: true
model:
  networks:
    clutter:
      cross: true
