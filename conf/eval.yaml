# motion-rvq-eval ckpt_path=P: the tokenizers' MPJPE protocol (motion_rvq/protocol.py) on one split, with the
# checkpoint's model and normalisation statistics, on the data it was trained on (the data of its
# run's config.yaml; data.key=value overrides apply on top). data=NAME evaluates on other data.
defaults:
  - data: demo      # used only when data= is given, or when the checkpoint has no run config.yaml
  - evaluator: default   # evaluator.dir=<the downloaded checkpoints/ folder>: FID and Diversity too
  - paths: default
  - hydra: default
  - _self_

ckpt_path: null     # required: a .ckpt written by motion-rvq-train
split: test         # train | val | test (the datamodule's length filters apply, as in validation)
batch_size: 32
repeats: 20         # see motion_rvq/protocol.py: with crop=first every repeat gives the same number
crop: first         # protocol=mpjpe: first (whole motions from frame 0) | random (the loaders' random crops)
eval:
  # auto: momask when an evaluator is given, else mpjpe. momask: MoMask's evaluation loader (random
  # crops, batches of 32, the last one dropped; each batch reconstructed zero-padded to max_length
  # as a whole), FID and Diversity with MPJPE on the same crops. t2mgpt: the same crops, each
  # reconstructed alone (T2M-GPT). mpjpe: MPJPE alone, by `crop`.
  protocol: auto
seed: 42
device: auto        # auto (cuda when available) | cpu | cuda | cuda:1 ...

data:
  pad_multiple: 1   # unused: eval batches raw motions itself, padded to the checkpoint's ratio

hydra:
  run:
    dir: outputs/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}
