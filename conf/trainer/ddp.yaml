# Data-parallel on GPUs (NCCL). Past one node: trainer.num_nodes=N under SLURM or torchrun.
# A rank that dies or hangs fails the run within ddp_timeout_s (a top-level key: torch's 30 min
# here, 120 s with trainer.accelerator=cpu, where a rank that dies fails it at once).
defaults:
  - gpu
strategy: ddp
devices: auto
# Keep false. The masked BatchNorm is its own SyncBatchNorm: in training under DDP it pools its
# statistics over every rank's real frames, and the gradient through them, by itself. Lightning's
# sync_batchnorm=true converts torch BatchNorm layers only (there are none here: it would do
# nothing); torch's SyncBatchNorm in their place would count padded frames in the statistics.
sync_batchnorm: false
