# KIT-ML (Plappert et al. 2016): 3,911 motions, 21 joints, 251 dims, 12.5 fps, positions in
# millimetres. Not shipped: point data.data_dir at your own copy (HumanML3D layout).
# MoMask's KIT settings (Guo et al., CVPR 2024): batch 512 of 64-frame windows, 20 epochs,
# quantization dropout 0.5 (model.quantization_dropout=0.5 and trainer.max_epochs=20 go with it).
# The text-to-motion loaders keep KIT motions of at least 24 frames (40 for HumanML3D).
_target_: datamodules.MotionDataModule
data_dir: ${paths.data_dir}/KIT-ML
feature_dim: 251
fps: 12.5                    # KIT-ML frame rate
batch_size: 512
num_workers: auto            # min(4, CPUs available - 1): 1 on 2 cores; an integer sets it
mode: window
window_length: 64
short_windows: drop
min_length: 24
max_length: 196
drop_longer_than: 199
pad_multiple: ${model.downsampling_ratio}
seed: ${seed}
mmap: false
resident: auto               # train split on the training device where it fits, batches gathered there
                             # (the loader's batches, without workers); true / false: always / never
on_bad_file: error
