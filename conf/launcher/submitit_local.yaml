# @package _global_
# The SLURM sweep's twin on this machine, through the same submitit launcher and settings
# (submitit/shared.yaml): motion-rvq-train -m +sweep=depth +launcher=submitit_local
# Every job of the sweep starts at once, each a new process; the sweep waits for them all.
# Here gpus_per_node sets CUDA_VISIBLE_DEVICES (GPUs 0..N-1, the same for every job); cpus_per_task and
# mem_gb are not enforced; the signal before the time limit comes 30 s before timeout_min.
defaults:
  - submitit/shared
  - override /hydra/launcher: submitit_local
