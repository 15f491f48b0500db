# Run and sweep directories named by their overrides (hydra.job.override_dirname, without the path-valued
# and cosmetic ones): <paths.run_root>/<task>/runs/<time>_<overrides>, and one root for a whole sweep, also
# over experiments of different tasks (-m 'experiment=glob(ablation_*)'):
# <paths.run_root>/multiruns/<time>/<n>_<task>_<overrides> (paths/default.yaml: outputs; debug configs: outputs/debug).
# <overrides> is key@value+key@value (model.loss.u@0.1+seed@1): neither = nor , so a path into a run directory
# is a plain Hydra value and a plain shell word (docs/configuration.md#hydra-run-directories-and-launchers).
run:
  dir: ${paths.run_root}/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S}${name_suffix:${hydra.job.override_dirname}}
sweep:
  dir: ${paths.run_root}/multiruns/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}_${task_name}${name_suffix:${hydra.job.override_dirname}}
job:
  chdir: false
  config:
    override_dirname:
      kv_sep: "@"
      item_sep: "+"
      exclude_keys: [experiment, ckpt_path, progress, trainer.enable_progress_bar, data.dataroot, data.detections,
                     data.train_detections, data.test_detections, data.bev, tracker.params_file, paths.output_dir,
                     paths.root_dir, paths.root, paths.run_root]
job_logging:
  root:
    level: INFO
