# @package _global_
# A training that finishes in seconds: tiny model, synthetic data, a few steps.
defaults:
  - override /data: synthetic

model:
  latent_dim: 32
  hidden_dim: 64
  num_embeddings: 32
trainer:
  max_steps: 10
  val_check_interval: 5
  enable_model_summary: false
data:
  batch_size: 8
callbacks:
  checkpoint:
    every_n_train_steps: 5
  num_render_motions: 2
