# NEBP's networks (Liang & Meyer, nn/nebp.py): the BEV encoder, the GNN interleaved with BP and its corrections
# f_rho of every PO's association row (a = 0 included), and a false-alarm network on appearance, score and class,
# sharpened at inference. Open choices as the authors' code.
_target_: nebp_lightning.nn.nebp.NebpNetworks
_partial_: true
encoder:
  _target_: nebp_lightning.nn.encoder.BevEncoder
  _partial_: true
  maps: [shape]             # NEBP's shape feature (the heat map is NEBP+'s)
  patch_size: 8             # BEV patch side in cells (the synthetic BEV renders 8 x 8 at 0.5 m)
  conv_channels: [32, 32]
  hidden: [128]
gnn:                        # the GNN and its corrections f_rho (null: off)
  _target_: nebp_lightning.nn.nebp.Gnn
  features: [motion, shape, bp, class]  # node features (box and heat are NEBP+'s), BP's messages, the class embedding
  node_dim: 32              # width of each node-feature branch (motion, shape)
  edge_dim: 32              # width of the edge embeddings e
  hidden: [64]              # hidden layers of every GNN function (leaky ReLU)
  passes: 3                 # GNN passes on one set of BP messages (the reference's 3)
  exchanges: 1              # BP -> GNN -> enhanced BP rounds per frame
  bp_iterations: 10         # data-association iterations of each BP run inside the networks
  pairs: gated              # GNN edges and L_A: the gated pairs, or all (every pair of a class)
  motion_scale: [10.0, 10.0, 2.0, 2.0]  # node positions (centred on the class's mean) and velocities divided by this
false_alarm:                # the false-alarm network and f_omega (null: off)
  _target_: nebp_lightning.nn.nebp.NebpFalseAlarm
  inputs: [shape, score, class]
  hidden: [64, 32]
  threshold: 0.5            # inference: f_omega thresholded at this ...
  sharpness: null           # ... or, a number s, sigmoid(s (logit - logit(threshold)))
class_dim: 8                # width of the class embedding E
box_scale: 1.0
