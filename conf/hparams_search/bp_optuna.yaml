# @package _global_
# Tune BP's parameters and output policy on a train split (docs/tuning.md):
#   python eval.py -m experiment=bp hparams_search=bp_optuna data.split=synth_train [hydra.sweeper.n_trials=N]
# TPE (Optuna) over the factors of tracker.scale (on each class's estimate), thresholds and the output
# policy, trial 0 being the estimate; the objective is the AMOTA of data.split (the fast devkit-exact evaluator). Two trials run at a
# time (joblib, one process each), sharing the estimate and the frames within a process. The best trial is
# written as SWEEP/best_params.yaml (nebp_lightning.tuning.BestParams), which tracker.params_file reads.
# data.split is the tuning split: report another one.
defaults:
  - override /hydra/sweeper: resumable_optuna   # Optuna, resumable from persistent storage (nebp_lightning.sweep)
  - override /hydra/sweeper/sampler: start_tpe   # TPE whose trial 0 is first_trial (nebp_lightning.sampler)
  - override /hydra/launcher: joblib

progress: false
eval:
  fast: true
  reuse_inputs: true
tracker:
  scale:              # the searched factors (1: the estimate); add any ClassParams field
    survival_prob: 1.0        # scales 1 - p_s, the death probability per step
    birth_mean: 1.0
    birth_vel_std: 1.0
    driving_noise_std: 1.0
    meas_std_pos: 1.0         # the estimate is the spread within the devkit's 2 m; a detector's displaced boxes lie beyond

hydra:
  mode: MULTIRUN        # a sweep with or without -m
  callbacks:
    best_params:
      _target_: nebp_lightning.tuning.BestParams
  launcher:
    n_jobs: 2
  sweeper:
    direction: maximize
    study_name: bp
    storage: null       # sqlite:///PATH.db: the study persists, and the same command resumes a killed sweep
    n_trials: 40
    n_jobs: 2           # trials asked per batch: one per launcher process
    sampler:
      seed: ${seed}
      n_startup_trials: 10
      first_trial:      # the estimate (factors 1), the configured thresholds and the default output policy
        tracker.scale.survival_prob: 1.0
        tracker.scale.birth_mean: 1.0
        tracker.scale.birth_vel_std: 1.0
        tracker.scale.driving_noise_std: 1.0
        tracker.scale.meas_std_pos: 1.0
        tracker.params.gate_sigma: ${tracker.params.gate_sigma}
        tracker.params.prune_threshold: ${tracker.params.prune_threshold}
        tracker.estimate_outliers: ${tracker.estimate_outliers}
        tracker.output_policy.submit_threshold: 0.01    # OutputPolicy's defaults (eval/output_policy.py)
        tracker.output_policy.combine: arithmetic
        tracker.output_policy.existence_weight: 0.5
        tracker.output_policy.missed_decay: 1.0
        tracker.output_policy.max_missed: 8             # the range's top (the default is no limit)
    params:
      tracker.scale.survival_prob: tag(log, interval(0.2, 5.0))
      tracker.scale.birth_mean: tag(log, interval(0.1, 10.0))
      tracker.scale.birth_vel_std: tag(log, interval(0.5, 2.0))
      tracker.scale.driving_noise_std: tag(log, interval(0.5, 4.0))
      tracker.scale.meas_std_pos: tag(log, interval(0.7, 2.0))
      tracker.params.gate_sigma: interval(3.0, 8.0)
      tracker.params.prune_threshold: tag(log, interval(1.0e-5, 1.0e-2))
      tracker.estimate_outliers: choice(false, true)   # the scale-mixture noise for displaced boxes (not in the paper)
      tracker.output_policy.submit_threshold: tag(log, interval(1.0e-3, 0.3))
      tracker.output_policy.combine: choice(arithmetic, geometric)
      tracker.output_policy.existence_weight: interval(0.0, 1.0)
      tracker.output_policy.missed_decay: interval(0.5, 1.0)
      tracker.output_policy.max_missed: int(interval(0, 8))
