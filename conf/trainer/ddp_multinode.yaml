# Data-parallel training over the nodes and tasks of a SLURM allocation (hydra/launcher=slurm with
# hydra.launcher.nodes=N hydra.launcher.tasks_per_node=D, or an sbatch script running srun python train.py):
# Lightning's SLURMEnvironment reads the ranks; num_nodes and devices follow the allocation (1 outside SLURM).
# On GPUs: trainer.accelerator=gpu trainer.strategy.process_group_backend=nccl.
defaults:
  - ddp

num_nodes: ${oc.decode:${oc.env:SLURM_NNODES,1}}
devices: ${oc.decode:${oc.env:SLURM_NTASKS_PER_NODE,1}}
