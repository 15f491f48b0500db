_target_: lightning.Trainer
default_root_dir: ${paths.output_dir}
accelerator: cpu
devices: 1
max_epochs: 3
num_sanity_val_steps: 0      # validation runs the devkit over whole scenes: not worth a sanity pass
check_val_every_n_epoch: 1
log_every_n_steps: 10
gradient_clip_val: 5.0
deterministic: false
enable_progress_bar: true
