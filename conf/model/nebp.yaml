# NEBP as published (Liang & Meyer, IEEE TSP 2024, arXiv 2212.08340; Table II, second row): a GNN on the
# data-association graph interleaved with BP, the learned correction of every PO's association row (a = 0
# included), a false-alarm network on appearance, score and class, sharpened at inference
# (src/nebp_lightning/nn/nebp.py); trained with NEBP+'s L_A and L_F (Table II) and, for the correction of beta_i(0),
# the reference's loss on the association marginals (L_R). Open choices as the authors' code.
defaults:
  - scheduler: null        # model/scheduler=cosine or step

_target_: nebp_lightning.lit.module.NebpPlusModule
_convert_: all
architecture: nebp
networks:
  use_affinity: true        # the GNN and its corrections f_rho of every PO's association row (a = 0 included)
  use_false_alarm: true     # the false-alarm network and f_omega
  use_motion: true          # node features: motion (MMSE estimate / measurement) and the BEV shape feature
  use_shape: true
  use_box: false            # NEBP+'s box and heat features, not NEBP's
  use_heat: false
  use_bp: true              # BP's messages (mu, nu, beta) into the GNN
  use_score: true           # the detection score as an input of the false-alarm network
  use_class: true           # class conditioning: a learned class embedding in every node state and the false-alarm input
  class_dim: 8
  patch_size: 8             # BEV patch side in cells (the synthetic BEV renders 8 x 8 at 0.5 m)
  encoder_conv_channels: [32, 32]
  encoder_hidden: [128]
  node_dim: 32              # width of each node-feature branch (motion, shape)
  edge_dim: 32              # width of the edge embeddings e
  gnn_hidden: [64]          # hidden layers of every GNN function (leaky ReLU)
  false_alarm_hidden: [64, 32]
  gnn_passes: 3             # GNN passes on one set of BP messages (the reference's 3)
  gnn_exchanges: 1          # BP -> GNN -> enhanced BP rounds per frame
  bp_iterations: 10         # data-association iterations of each BP run inside the networks
  affinity_pairs: gated     # GNN edges and L_A: the gated pairs, or all (every pair of a class)
  false_alarm_threshold: 0.5     # inference: f_omega thresholded at this ...
  false_alarm_sharpness: null    # ... or, a number s, sigmoid(s (logit - logit(threshold)))
  motion_scale: [10.0, 10.0, 2.0, 2.0]  # node positions (centred on the class's mean) and velocities divided by this
  box_scale: 1.0
loss:
  u: 0.5                    # weight of L_F2 (false alarms), u in [0, 1]
  affinity_weight: 1.0
  false_alarm_weight: 1.0
  association_weight: 1.0   # L_R, the reference's loss on the association marginals after the enhancement: it trains
  missed_weight: 0.01       # the correction of beta_i(0) (with the row); missed_weight on the a = 0 term, as the reference
init_bias:                  # start near plain BP: relu(f_rho) ~ 0 (a = 0 included), f_omega ~ 1
  affinity: -3.0
  false_alarm: 3.0
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 3.0e-4                # NEBP+'s, so that the rows differ in their networks only (the reference's 1e-4 goes with
                            # an optimizer step per class and frame of nuScenes, far more steps than an epoch here)
  weight_decay: 0.0
seed: ${seed}
