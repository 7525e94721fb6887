# motion-rvq-train: compose the groups, seed, instantiate, fit, write results.
defaults:
  - model: motion_s
  - data: demo
  - loss: default
  - optim: adamw
  - trainer: default
  - logger: tensorboard
  - callbacks: default
  - evaluator: default
  - paths: default
  - hydra: default
  - experiment: null
  - debug: null
  - hparams_search: null
  - _self_

seed: 42
ckpt_path: null   # a .ckpt to resume from, training in this run's directory
resume: null      # a run directory to continue in, with its saved config and TensorBoard run
resume_fallback: false  # resume=<dir>: if last.ckpt cannot be used, continue from the newest good checkpoint of the run
eval_train_split: true  # at the end, the final model's MPJPE on the train split too (train_split/mpjpe_mm): what it learned, beside how far it generalises
ddp_timeout_s: null  # DDP: seconds a rank waits for the others in a collective before the run fails (a rank that died or hung); null: 120 on CPU (gloo), torch's 30 min on GPUs (NCCL)
