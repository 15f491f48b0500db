# @package _global_
# python train.py -m hparams_search=loss_u experiment=nebp_plus: a grid over the L_F2 weight u and the
# learning rate with Hydra's basic sweeper; each run reports its validation AMOTA (train.py returns it).
hydra:
  mode: MULTIRUN        # a sweep with or without -m
  sweeper:
    params:
      model.loss.u: 0.1,0.5,1.0
      model.optimizer.lr: 3e-4,1e-3
