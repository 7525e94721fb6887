# @package _global_
# Sweep jobs as SLURM jobs: motion-rvq-train -m +sweep=codebook_size +launcher=slurm trainer=gpu
# For multi-GPU jobs set tasks_per_node = gpus_per_node = trainer.devices (Lightning reads SLURM's env).
defaults:
  - override /hydra/launcher: submitit_slurm

hydra:
  launcher:
    timeout_min: 1440
    nodes: 1
    tasks_per_node: 1
    gpus_per_node: 1
    cpus_per_task: 8
    mem_gb: 32
    partition: ${oc.env:SLURM_PARTITION,null}
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j
