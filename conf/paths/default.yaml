# Where runs go: every run and sweep directory lies under `root` (paths.root=/scratch/me/runs moves them all;
# `tensorboard --logdir` that directory then shows them), debug configs under `root`/debug (`run_root`).
root: outputs
run_root: ${paths.root}          # the root of this kind of run: debug/default.yaml sets ${paths.root}/debug
root_dir: ${hydra:runtime.cwd}   # the working directory the command was started in
output_dir: ${hydra:runtime.output_dir}   # this run's directory
