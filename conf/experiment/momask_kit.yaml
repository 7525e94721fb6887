# @package _global_
# KIT-ML as MoMask trains it: batch 512, quantization dropout 0.5 (MoMask issue #63).
defaults:
  - override /data: kit
  - override /trainer: gpu

model:
  quantization_dropout: 0.5
data:
  batch_size: 512
optim:
  warmup_steps: 2000
trainer:
  max_steps: 50000
  val_check_interval: 2000
