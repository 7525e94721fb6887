# @package _global_
# What a sweep job asks for, the same through SLURM (+launcher=slurm) and on this machine
# (+launcher=submitit_local); each of those two files adds its executor and what only it knows.
hydra:
  launcher:
    timeout_min: 1440         # the job's time limit; the signal before it (USR2) stops training at a batch end
    nodes: 1
    tasks_per_node: 1         # SLURM: one task per GPU under DDP (= trainer.devices); the local executor: keep 1
    gpus_per_node: 1
    cpus_per_task: 8
    mem_gb: 32
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j   # submitit's pickles and each job's stdout/stderr
  callbacks:
    requeue:                  # the signal before the time limit: last.ckpt at the batch end, then requeue
      _target_: motion_rvq.runs.requeue.RequeueAfterCheckpoint
