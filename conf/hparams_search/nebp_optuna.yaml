# @package _global_
# Tune NEBP+ training on the validation split (docs/tuning.md):
#   python train.py -m hparams_search=nebp_optuna [experiment=nebp_plus] [hydra.sweeper.n_trials=N]
# TPE (Optuna) over the L_F2 weight u, the learning rate and the training window length; the objective is
# the validation AMOTA of data.split that train.py returns (the checkpoint selected on it). Each trial still
# reports its selected checkpoint on data.test_split (OUT/test/): compare trials on validation only, and
# report the test figure of the best one. Two trials run at a time (joblib, one process each).
defaults:
  - override /hydra/sweeper: resumable_optuna   # Optuna, resumable from persistent storage (nebp_lightning.sweep)
  - override /hydra/sweeper/sampler: start_tpe   # TPE whose trial 0 is first_trial (nebp_lightning.sampler)
  - override /hydra/launcher: joblib

progress: false

hydra:
  mode: MULTIRUN        # a sweep with or without -m
  callbacks:
    best_training:      # SWEEP/best_params.yaml: the best trial's values, run directory and checkpoint
      _target_: nebp_lightning.tuning.BestTraining
  launcher:
    n_jobs: 2
  sweeper:
    direction: maximize
    study_name: nebp
    storage: null       # sqlite:///PATH.db: the study persists, and the same command resumes a killed sweep
    n_trials: 20
    n_jobs: 2
    sampler:
      seed: ${seed}
      n_startup_trials: 8
      first_trial:      # the configured defaults
        model.loss.u: ${model.loss.u}
        model.optimizer.lr: ${model.optimizer.lr}
        data.window_length: ${data.window_length}
    params:
      model.loss.u: interval(0.0, 1.0)
      model.optimizer.lr: tag(log, interval(1.0e-4, 3.0e-3))
      data.window_length: int(interval(4, 16))
