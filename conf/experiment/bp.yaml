# @package _global_
# Model-based BP tracker, no networks (paper Table II, row "BP"). The tracker group stays selectable:
# `python eval.py experiment=bp tracker=gaussian`.
task_name: bp
tags: [bp]
