# NEBP+ (paper Sec. III-B to III-D): networks, losses, optimizer. The networks are model/networks/nebp_plus.yaml;
# Table II's rows change its components (conf/experiment/ablation_*).
defaults:
  - networks: nebp_plus
  - scheduler: null        # model/scheduler=cosine or step

_target_: nebp_lightning.lit.module.NebpPlusModule
_convert_: all
loss:
  u: 0.5                    # weight of L_F2 (false alarms), u in [0, 1]
  affinity_weight: 1.0
  false_alarm_weight: 1.0
  clutter_reference_points: 64  # L_C: points drawn from BP's clutter density per class and frame (with D_Clu)
init_bias:                  # start near plain BP: relu(f_rho) ~ 0, f_omega ~ 1 (likelihood_ratio form: LR = 1)
  affinity: -3.0
  false_alarm: 3.0
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 3.0e-4                 # 1e-3 memorises synth_train within one epoch (validation AMOTA falls after it)
  weight_decay: 0.0
seed: ${seed}
