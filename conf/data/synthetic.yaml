# Procedural motion (datamodules/synthetic.py), generated into data_dir on first use: small and
# fast, for tests and smoke runs. data.builder_kwargs.num_motions=256 makes a bigger set.
_target_: datamodules.MotionDataModule
data_dir: ${paths.data_dir}/synthetic
builder: synthetic
builder_kwargs:
  num_motions: 64
feature_dim: 263
fps: 20.0
batch_size: 16
num_workers: 0
mode: window
window_length: 64
short_windows: pad
min_length: 40
max_length: 196
drop_longer_than: 199
pad_multiple: ${model.downsampling_ratio}
seed: ${seed}
mmap: false
resident: auto               # train split on the training device where it fits, batches gathered there
                             # (the loader's batches, without workers); true / false: always / never
on_bad_file: error
