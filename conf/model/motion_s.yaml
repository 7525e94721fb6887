# The seed card's Motion-S RVQ-VAE.
input_dim: ${data.feature_dim}
output_dim: ${data.feature_dim}
latent_dim: 256
downsampling_ratio: 4
num_quantizers: 6
num_embeddings: 512
commitment_cost: 1.0
decay: 0.99
quantization_dropout: 0.2
hidden_dim: 512
num_layers: 4
dead_code_threshold: 1.0
# torch.compile of encoder and decoder, in place (checkpoints are the same either way): false,
# true (inductor) or a torch.compile backend name. Not part of the saved model config.
compile: false
