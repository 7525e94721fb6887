# Data-parallel on GPUs (NCCL). Past one node: trainer.num_nodes=N under SLURM or torchrun.
defaults:
  - gpu
strategy: ddp
devices: auto
sync_batchnorm: false   # the masked BatchNorm reduces its statistics itself (see the DDP notes)
