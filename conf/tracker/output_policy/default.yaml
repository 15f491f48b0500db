# The output policy (eval/output_policy.py): which POs are submitted and with which tracking score.
# null: the value of tracker.params_file's `output_policy` section when it has one, else the default shown.
submit_threshold: null   # 0.01: POs with existence r >= this are submitted
combine: null            # arithmetic: w r + (1 - w) s of existence r and detection score s; geometric: r^w s^(1-w)
existence_weight: null   # 0.5: w
missed_decay: null       # 1.0: the score is multiplied by this once per consecutive step without a detection
max_missed: null         # no limit: a PO missed in more than this many consecutive steps is not submitted
