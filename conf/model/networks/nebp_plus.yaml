# NEBP+'s networks (paper Sec. III-B, Fig. 2): the BEV encoder D, the affinity network D_Aff (f_rho) and the
# false-alarm rejection network D_Far (f_omega). Each component is a factory (`_partial_`) that NebpPlusNetworks
# calls with what only the data tells (the BEV maps' widths, the loss weight u); null switches one off. Table II's
# rows are experiment files that change `affinity.features` or switch a network off (conf/experiment/ablation_*).
defaults:
  - _self_
  - clutter: null           # the config group of `clutter` below (model/networks/clutter/intensity.yaml)

_target_: nebp_lightning.nn.nebp_plus.NebpPlusNetworks
_partial_: true
encoder:                    # D of eqs. (D1), (D2): two convolutions and an MLP per BEV map
  _target_: nebp_lightning.nn.encoder.BevEncoder
  _partial_: true
  maps: [shape, heat]       # the BEV feature map (shape) and heatmap (heat)
  patch_size: 8             # BEV patch side in cells (the synthetic BEV renders 8 x 8 at 0.5 m)
  conv_channels: [32, 32]
  hidden: [128]
  statistics: false         # not in the paper: the MLP also takes each patch channel's max and mean
  heat_class_aligned: false # not in the paper: each heat patch's channel groups reordered, its class's group first
affinity:                   # the affinity coefficient f_rho (null: off)
  _target_: nebp_lightning.nn.affinity.AffinityNetwork
  _partial_: true
  features: [motion, box, shape, heat, bp]  # the similarities R_m, R_b, R_s, R_h and the BP message R_BP
  similarity_hidden: [64, 32]
  weight_hidden: [128, 64]
  affinity_hidden: [16, 16]
  motion_scale: [1.0, 1.0, 2.0, 2.0]   # L_m divided by this (m, m, m/s, m/s)
  box_scale: 1.0
  pairs: gated              # f_rho and L_A on the gated pairs, or all (every pair of a class, the paper's sums)
false_alarm:                # the false-alarm rejection coefficient f_omega (null: off)
  _target_: nebp_lightning.nn.false_alarm.FalseAlarmNetwork
  _partial_: true
  inputs: [box, shape, heat]  # the paper's; not in the paper: score (the detection score), class (its one-hot class)
  hidden: [128, 64]
  box_scale: 1.0
  form: coefficient         # the paper; likelihood_ratio (not in the paper): u f_omega / (1 - f_omega) scales them
clutter: null               # D_Clu (not in the paper, off): model/networks/clutter=intensity switches it on
