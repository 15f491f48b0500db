# The table of the networks' modules and parameter counts at the start of training (Lightning's default depth).
model_summary:
  _target_: lightning.pytorch.callbacks.ModelSummary
  max_depth: 1
