# AdamW (lr, betas, weight_decay), a linear warm-up over warmup_steps, then schedule: constant |
# cosine (down to min_lr_ratio * lr) | step (lr *= gamma at each of milestones, in steps).
# The other keys at the optim schema's defaults (OptimConfig in motion_rvq/config/schema.py).
defaults:
  - /schema/optim@_here_
  - _self_

warmup_steps: 50        # MoMask: 2000 at batch 256
