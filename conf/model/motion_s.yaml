# The Motion-S RVQ-VAE: RVQVAE's arguments at their defaults (the model schema reads
# them from motion_rvq/model/rvqvae.py), on the data's features; model.<argument>=value sets one.
# compile: torch.compile of the whole training step, the quantizer included (fullgraph: a graph per
# quantization-dropout depth and one for validation; no module is wrapped, so checkpoints are the
# same either way): false, true (inductor) or a torch.compile backend name. Not part of the saved
# model config.
defaults:
  - /schema/model@_here_
  - _self_

input_dim: ${data.feature_dim}
output_dim: ${data.feature_dim}
