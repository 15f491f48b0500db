"""Hydra plugins of nebp-lightning: the resumable Optuna sweeper of `hparams_search` and one-line errors for
the sweeper and launchers of the `tune` and `slurm` extras when they are not installed."""
