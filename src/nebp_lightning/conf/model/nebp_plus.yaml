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
  use_range: false          # not in the paper: the distance to the ego vehicle (/ range_scale m) as an input of D_Far
  range_scale: 54.0
  use_speed: false          # not in the paper: the detection's speed |(vx, vy)| (/ speed_scale m/s) as an input of D_Far
  speed_scale: 10.0
  use_support: false        # not in the paper: the temporal support (data/support.py: the previous frame's nearest box of the class, moved by its velocity: distance, score) as an input of D_Far
  use_cross_support: false  # not in the paper: the same against the previous frame's boxes of the other classes (a box of the wrong class continues another class's boxes)
  affinity_attenuation: false  # not in the paper: f_rho < 0 scales its pair's legacy message by exp(f_rho) (the paper's relu keeps only the boost; nn/enhancement.py)
  affinity_existence: false    # not in the paper: the PO's existence joins the motion difference in the affinity network (nn/affinity.py)
  use_proximity: false      # not in the paper: the legacy-PO proximity (nn/features.py legacy_proximity: the distance to the nearest established and to the nearest PO of the class, its existence) as an input of D_Far
  clutter_intensity: false  # not in the paper: D_Clu learns how much denser the false alarms lie around the POs than BP's uniform clutter density, and scales each measurement's messages by the inverse (trained by L_C; nn/clutter.py)
  clutter_hidden: [32, 32]
  clutter_claim: false      # not in the paper: D_Clu also reads d_claim, how far the nearest established PO's nearest other measurement lies (nn/features.py point_claim: a detection displaced from its object is the object's only one)
  clutter_cross: false      # not in the paper: D_Clu also reads how far the nearest established PO of another class lies, and its class (nn/features.py point_cross_proximity: a box of the wrong class lies on its object's PO)
  birth_false_alarm: false  # not in the paper: a second D_Far, trained on new objects' detections against false alarms, scales the new-PO side (likelihood_ratio form only; nn/enhancement.py)
  false_alarm_shape: true   # D_Far takes the shape feature (the paper); false (not in the paper): the affinity network only
  false_alarm_form: coefficient  # the paper; likelihood_ratio (not in the paper): u f_omega / (1 - f_omega) scales the messages
  false_alarm_max_ratio: null    # not in the paper: cap c of that ratio (likelihood_ratio only); 1: the networks only weaken measurements, as f_omega <= 1 in the paper (nn/enhancement.py)
  patch_size: 8             # BEV patch side in cells (the synthetic BEV renders 8 x 8 at 0.5 m)
  encoder_conv_channels: [32, 32]
  encoder_hidden: [128]
  affinity_trains_encoder: true # the paper: L_A and L_F both train the shared BEV encoder; false: L_F only
  encoder_statistics: false # not in the paper: the encoder's MLP also takes each patch channel's max and mean
  heat_class_aligned: false # not in the paper: each heat patch's channel groups reordered so its class's group comes first
  similarity_hidden: [64, 32]
  weight_hidden: [128, 64]
  affinity_hidden: [16, 16]
  false_alarm_hidden: [128, 64]
  motion_scale: [1.0, 1.0, 2.0, 2.0]   # L_m divided by this (m, m, m/s, m/s)
  box_scale: 1.0
loss:
  u: 0.5                    # weight of L_F2 (false alarms), u in [0, 1]
  affinity_weight: 1.0
  false_alarm_weight: 1.0
  state_weight: 0.0         # not in the paper: weight of L_S, the expected Huber distance between what the association sends each PO and its object (nn/losses.py state_loss); 0: off
  clutter_reference_points: 64  # L_C: points drawn from BP's clutter density per class and frame (with networks.clutter_intensity)
  false_alarm_gated: false  # not in the paper: L_F only on the measurements inside some legacy PO's gate (those whose legacy messages f_omega scales; with networks.birth_false_alarm the birth head serves the rest)
clutter_lr: 1.0e-2          # not in the paper: the learning rate of the clutter network (networks.clutter_intensity), whose log ratios reach 5 within a few hundred steps only at this rate
affinity_lr_scale: 1.0      # not in the paper: the affinity network trains at optimizer.lr x this (D_Far and the encoder at lr)
detach_between_frames: false  # true: no gradient from a frame's losses into the earlier frames of its window
init_bias:                  # start near plain BP: relu(f_rho) ~ 0, f_omega ~ 1 (likelihood_ratio form: LR = 1)
  affinity: -3.0
  false_alarm: 3.0
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 3.0e-4                 # 1e-3 memorises synth_train within one epoch (validation AMOTA falls after it)
  weight_decay: 0.0
seed: ${seed}
