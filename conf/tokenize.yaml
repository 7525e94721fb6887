# motion-rvq-tokenize ckpt_path=P out_dir=O: the tokens of every motion of a split, whole, normalised
# with the checkpoint's statistics, of the data it was trained on (the data of its run's config.yaml;
# data.key=value overrides apply on top). data=NAME (and data.data_dir=...) tokenizes other data.
defaults:
  - data: demo      # used only when data= is given, or when the checkpoint has no run config.yaml
  - paths: default
  - hydra: default
  - _self_

ckpt_path: null     # required: a .ckpt written by motion-rvq-train
out_dir: null       # required: where <name>.npy and index.json go
split: test         # train | val | test | all (the three together)
seed: 42
device: auto        # auto (cuda when available) | cpu | cuda ...

data:
  pad_multiple: 1   # unused: tokenize reads the raw files itself

hydra:
  run:
    dir: outputs/tokenize/${now:%Y-%m-%d}/${now:%H-%M-%S}
