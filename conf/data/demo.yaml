# Real motion capture (DeepMimic clips), built once by datamodules/demo.py through the project's
# own feature pipeline and cached in data_dir. The default data: a training in minutes on a CPU.
# Train on random 64-frame windows; validate on whole motions (see datamodules/datamodule.py).
_target_: datamodules.MotionDataModule
data_dir: ${paths.data_dir}/demo
builder: demo
builder_kwargs: {}
feature_dim: 263             # SMPL-22 HumanML3D features; the model's input_dim follows it
fps: 20.0
batch_size: 32
num_workers: 0
mode: window
window_length: 64
short_windows: pad           # motions shorter than the window come whole, padded and masked
min_length: 40
max_length: 196
drop_longer_than: 199
pad_multiple: ${model.downsampling_ratio}
seed: ${seed}
mmap: false
resident: auto               # train split on the training device where it fits, batches gathered there
                             # (the loader's batches, without workers); true / false: always / never
on_bad_file: error
