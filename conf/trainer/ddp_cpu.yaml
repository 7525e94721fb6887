# Two CPU processes (gloo): for tests and for trying DDP without GPUs. A rank that dies fails the
# run at once; one that hangs, after ddp_timeout_s (a top-level key; 120 s by default on CPU).
defaults:
  - default
accelerator: cpu
strategy: ddp_spawn
devices: 2
