# Two CPU processes (gloo): for tests and for trying DDP without GPUs.
defaults:
  - default
accelerator: cpu
strategy: ddp_spawn
devices: 2
