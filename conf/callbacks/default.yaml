# train.py's callbacks, one file each; add one with callbacks=[default,early_stopping] (or rich_progress_bar),
# or set one off with callbacks.learning_rate_monitor=null.
defaults:
  - model_checkpoint
  - learning_rate_monitor
  - model_summary
  - progress_bar
  - _self_
