# @package _global_
# Tune BP's output policy only (docs/tuning.md): bp_optuna with the estimate and the
# configured thresholds kept, TPE over which POs are submitted and how a missed PO is scored:
#   python eval.py -m experiment=bp hparams_search=bp_policy data.split=synth_train [hydra.sweeper.n_trials=N]
# Four searched keys instead of eleven: on the embedded data the 16 tuning scenes then pick settings that win on
# both held-out splits, where the full search over-fits them (it loses on synth_val).
defaults:
  - bp_optuna
  - _self_

hydra:
  sweeper:
    study_name: bp_policy
    params:             # a plain value is fixed (not searched)
      tracker.scale.survival_prob: 1.0
      tracker.scale.birth_mean: 1.0
      tracker.scale.birth_vel_std: 1.0
      tracker.scale.driving_noise_std: 1.0
      tracker.params.gate_sigma: ${tracker.params.gate_sigma}
      tracker.params.prune_threshold: ${tracker.params.prune_threshold}
      tracker.output_policy.submit_threshold: tag(log, interval(1.0e-3, 0.1))
      tracker.output_policy.combine: arithmetic
      tracker.output_policy.existence_weight: interval(0.2, 0.8)
      tracker.output_policy.missed_decay: interval(0.5, 1.0)
      tracker.output_policy.max_missed: int(interval(2, 8))
