# Sweeps on a SLURM cluster through submitit (pip install 'nebp-lightning[slurm]'): one SLURM job per run,
#   python train.py -m hydra/launcher=slurm hydra.launcher.partition=PART experiment=nebp_plus seed=0,1,2
# A GPU per run: add trainer=gpu hydra.launcher.gpus_per_node=1. Several processes per run (DDP over
# nodes): trainer=ddp_multinode hydra.launcher.nodes=N hydra.launcher.tasks_per_node=D (Lightning reads the
# SLURM environment for the ranks). hydra/launcher=submitit_local runs the same jobs on this machine.
defaults:
  - submitit_slurm

timeout_min: 240          # the main job takes ~8 minutes on 2 CPU cores; nuScenes-sized splits much longer
cpus_per_task: 4          # data loading and the devkit's evaluation run on the CPU
tasks_per_node: 1
nodes: 1
mem_gb: 16                # a nuScenes-sized split: 150 scenes x 500 boxes peaks at about 2.2 GB in eval.py
max_num_timeout: 2        # requeue a run that hit the time limit (resume: docs/configuration.md)
