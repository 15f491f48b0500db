# Training and validation progress: Lightning's tqdm bar on a terminal; when stderr is not a terminal (a log
# file, SLURM) a line every `interval` seconds and at the end of each epoch instead of redraws.
progress_bar:
  _target_: nebp_lightning.lit.progress_bar.ProgressBar
  interval: 30.0
