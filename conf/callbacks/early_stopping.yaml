# Stop when validation AMOTA has not improved for `patience` validations: callbacks=[default,early_stopping]
early_stopping:
  _target_: lightning.pytorch.callbacks.EarlyStopping
  monitor: val/amota
  mode: max
  patience: 3
  min_delta: 0.0
