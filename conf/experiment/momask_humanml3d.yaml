# @package _global_
# The published recipe of MoMask's RVQ tokenizer on HumanML3D (batch 256 of 64-frame windows,
# AdamW 2e-4 (0.9, 0.99), 2,000 warm-up steps, lr x 0.1 at 150k and 250k), on one GPU.
defaults:
  - override /data: humanml3d
  - override /trainer: gpu

data:
  batch_size: 256
optim:
  lr: 2.0e-4
  warmup_steps: 2000
  schedule: step
  milestones: [150000, 250000]
trainer:
  max_steps: 300000
  val_check_interval: 5000
callbacks:
  checkpoint:
    every_n_train_steps: 5000
