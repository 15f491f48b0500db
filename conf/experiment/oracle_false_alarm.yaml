# @package _global_
# Oracle of the false-alarm rejection coefficient only (f_rho left to BP: 0).
defaults:
  - oracle

task_name: oracle_false_alarm
tags: [oracle, oracle_false_alarm]
oracle:
  affinity: false
