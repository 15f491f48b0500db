# NEBP as published (Liang & Meyer, IEEE TSP 2024, arXiv 2212.08340; Table II, second row): a GNN on the
# data-association graph interleaved with BP, the learned correction of every PO's association row (a = 0
# included), a false-alarm network on appearance, score and class, sharpened at inference
# (src/nebp_lightning/nn/nebp.py, model/networks/nebp.yaml); trained with NEBP+'s L_A and L_F (Table II) and, for
# the correction of beta_i(0), the reference's loss on the association marginals (L_R). Open choices as the
# authors' code.
defaults:
  - networks: nebp         # model/networks/nebp.yaml
  - scheduler: null        # model/scheduler=cosine or step

_target_: nebp_lightning.lit.module.NebpPlusModule
_convert_: all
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
