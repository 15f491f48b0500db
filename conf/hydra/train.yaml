# train.py's run directory: as hydra/default, except that a run resumed from RUN/checkpoints/*.ckpt
# (ckpt_path=...) continues in RUN, so that its checkpoint callbacks keep their state (best_model_score)
defaults:
  - default
run:
  dir: ${resume_run_dir:${ckpt_path},${paths.run_root}/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S}${name_suffix:${hydra.job.override_dirname}}}
