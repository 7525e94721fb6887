run:
  # a resumed run continues in its own directory
  dir: ${mrvq.resume_run_dir:${resume},outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}}
sweep:
  dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
callbacks:
  sweep_status:
    _target_: motion_rvq.runs.sweeps.SweepStatus
