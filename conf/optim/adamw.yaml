lr: 2.0e-4
betas: [0.9, 0.99]
weight_decay: 0.0
warmup_steps: 50        # linear warm-up (MoMask: 2000 at batch 256)
schedule: constant      # constant | cosine | step
milestones: []          # for schedule=step: steps at which lr *= gamma
gamma: 0.1
min_lr_ratio: 0.0       # for schedule=cosine
