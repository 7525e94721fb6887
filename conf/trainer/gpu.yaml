defaults:
  - default
accelerator: gpu
devices: 1
precision: bf16-mixed
deterministic: false
benchmark: true
max_steps: 20000
val_check_interval: 1000
