# One GPU. precision: bf16-mixed (default here: convolutions in bfloat16 under autocast; the
# quantizer, its codebooks and EMA statistics, the BatchNorm statistics, the losses and the
# metrics stay float32), or 32-true for full float32 (trainer=gpu trainer.precision=32-true).
# model.compile=true compiles the whole step on top of either (torch.compile, inductor, fullgraph:
# the quantizer included, one graph per quantization-dropout depth and one for validation).
defaults:
  - default
accelerator: gpu
devices: 1
precision: bf16-mixed
deterministic: false
benchmark: true
max_steps: 20000
val_check_interval: 1000
log_every_n_steps: 50          # every step's scalars still reach TensorBoard, and the non-finite-loss flags are checked: read back 50 steps at a time
