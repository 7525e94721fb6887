# motion-rvq-eval ckpt_path=P: the tokenizers' MPJPE protocol (motion_rvq/protocol.py) on one split, with the
# checkpoint's model and normalisation statistics, on the data it was trained on (the data of its
# run's config.yaml; data.key=value overrides apply on top). data=NAME evaluates on other data.
defaults:
  - data: demo      # used only when data= is given, or when the checkpoint has no run config.yaml
  - paths: default
  - hydra: default
  - _self_

ckpt_path: null     # required: a .ckpt written by motion-rvq-train
split: test         # train | val | test (the datamodule's length filters apply, as in validation)
batch_size: 32
repeats: 20         # see motion_rvq/protocol.py: with crop=first every repeat gives the same number
crop: first         # first: whole motions from frame 0 | random: the evaluation loaders' random crops
seed: 42
device: auto        # auto (cuda when available) | cpu | cuda | cuda:1 ...

data:
  pad_multiple: 1   # unused: eval batches raw motions itself, padded to the checkpoint's ratio

hydra:
  run:
    dir: outputs/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}
