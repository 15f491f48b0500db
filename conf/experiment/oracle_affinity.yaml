# @package _global_
# Oracle of the affinity coefficient only (f_omega left to BP: 1).
defaults:
  - oracle

task_name: oracle_affinity
tags: [oracle, oracle_affinity]
oracle:
  false_alarm: false
