# @package _global_
# What every debug config shares: its runs land under <paths.root>/debug/ (outputs/debug/<task>/runs/...) and
# log to CSV, apart from the real runs that `tensorboard --logdir outputs` compares. The experiment's task_name
# stays, so run names, labels and collect_results.py rows keep the experiment (and the debug=... override).
defaults:
  - override /logger: csv

paths:
  run_root: ${paths.root}/debug
