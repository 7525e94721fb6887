# @package _global_
# Parallel sweep jobs on this machine: motion-rvq-train -m +sweep=depth +launcher=joblib
# Each job runs in its own process; give each a share of the cores (trainer threads follow torch's default).
defaults:
  - override /hydra/launcher: joblib

hydra:
  launcher:
    n_jobs: 2
