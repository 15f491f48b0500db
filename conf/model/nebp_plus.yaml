# NEBP+ (paper Sec. III-B to III-D): networks, losses, optimizer. Table II rows switch `networks.use_*`.
defaults:
  - scheduler: null        # model/scheduler=cosine or step

_target_: nebp_lightning.lit.module.NebpPlusModule
_convert_: all
architecture: nebp_plus    # the networks: nebp_plus (paper Sec. III-B) or nebp (model=nebp, Table II row NEBP)
networks:
  use_affinity: true        # the affinity coefficient f_rho
  use_false_alarm: true     # the false-alarm rejection coefficient f_omega
  use_motion: true          # affinity features: motion, box, shape, heat differences and the BP message
  use_box: true
  use_shape: true
  use_heat: true
  use_bp: true
  use_score: false          # not in the paper: the detection score as an input of D_Far
  use_class: false          # not in the paper: the detection class (one-hot) as an input of D_Far
  clutter_intensity: false  # not in the paper: D_Clu learns how much denser the false alarms lie around the POs than BP's uniform clutter density, and scales each measurement's messages by the inverse (trained by L_C; nn/clutter.py)
  clutter_hidden: [32, 32]
  clutter_cross: false      # not in the paper: D_Clu also reads how far the nearest established PO of another class lies, and its class (nn/features.py point_cross_proximity: a box of the wrong class lies on its object's PO)
  false_alarm_form: coefficient  # the paper; likelihood_ratio (not in the paper): u f_omega / (1 - f_omega) scales the messages
  patch_size: 8             # BEV patch side in cells (the synthetic BEV renders 8 x 8 at 0.5 m)
  encoder_conv_channels: [32, 32]
  encoder_hidden: [128]
  encoder_statistics: false # not in the paper: the encoder's MLP also takes each patch channel's max and mean
  heat_class_aligned: false # not in the paper: each heat patch's channel groups reordered so its class's group comes first
  similarity_hidden: [64, 32]
  weight_hidden: [128, 64]
  affinity_hidden: [16, 16]
  false_alarm_hidden: [128, 64]
  motion_scale: [1.0, 1.0, 2.0, 2.0]   # L_m divided by this (m, m, m/s, m/s)
  affinity_pairs: gated     # f_rho scored and L_A taken on the gated pairs, or all (every pair of a class, the paper's sums)
  box_scale: 1.0
loss:
  u: 0.5                    # weight of L_F2 (false alarms), u in [0, 1]
  affinity_weight: 1.0
  false_alarm_weight: 1.0
  clutter_reference_points: 64  # L_C: points drawn from BP's clutter density per class and frame (with networks.clutter_intensity)
clutter_lr: 1.0e-2          # not in the paper: the learning rate of the clutter network (networks.clutter_intensity), whose log ratios reach 5 within a few hundred steps only at this rate
init_bias:                  # start near plain BP: relu(f_rho) ~ 0, f_omega ~ 1 (likelihood_ratio form: LR = 1)
  affinity: -3.0
  false_alarm: 3.0
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 3.0e-4                 # 1e-3 memorises synth_train within one epoch (validation AMOTA falls after it)
  weight_decay: 0.0
seed: ${seed}
