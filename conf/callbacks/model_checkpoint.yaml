# The best checkpoint on validation AMOTA and the last one (resume, held-out checks of later epochs).
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch_{epoch:03d}"
  monitor: val/amota        # the best checkpoint is kept on validation AMOTA
  mode: max
  save_last: false          # last.ckpt comes from last_checkpoint below
  save_top_k: 1
  auto_insert_metric_name: false
  enable_version_counter: false   # a resumed run that saves an epoch again overwrites its file (no -v1 copy)
last_checkpoint:            # the weights after every epoch: lightning 2.6's save_last writes only when a new
  _target_: lightning.pytorch.callbacks.ModelCheckpoint   # best is kept
  dirpath: ${paths.output_dir}/checkpoints
  filename: last
  monitor: null
  save_top_k: 1
  enable_version_counter: false
