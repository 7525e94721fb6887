# @package _global_
# Sweep jobs as SLURM jobs: motion-rvq-train -m +sweep=codebook_size +launcher=slurm trainer=gpu
# For multi-GPU jobs set tasks_per_node = gpus_per_node = trainer.devices (Lightning reads SLURM's env).
# Resources: submitit/shared.yaml (the same for +launcher=submitit_local); here what only SLURM knows.
defaults:
  - submitit/shared
  - override /hydra/launcher: submitit_slurm

hydra:
  launcher:
    partition: ${oc.env:SLURM_PARTITION,null}
    signal_delay_s: 120       # sbatch --signal=USR2@120: the job stops with last.ckpt written and is requeued
    max_num_timeout: 3        # requeues after reaching the time limit (preemptions do not count)
