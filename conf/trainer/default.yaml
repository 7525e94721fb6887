# Lightning Trainer arguments. Sized so the default job (data=demo) ends in minutes on 2 CPU cores.
accelerator: auto
devices: 1
num_nodes: 1                     # machines (torchrun or SLURM starts the processes on each)
max_steps: 600
max_epochs: -1
val_check_interval: 200          # training batches between validations, counted across epochs
check_val_every_n_epoch: null
log_every_n_steps: 1
num_sanity_val_steps: 0
gradient_clip_val: null
precision: 32-true
deterministic: true
benchmark: false
enable_model_summary: true
