# HumanML3D (Guo et al., CVPR 2022): 263-dim SMPL-22 features at 20 fps. Never shipped (AMASS
# terms): point data.data_dir at your own copy (new_joint_vecs/, train.txt, val.txt, test.txt,
# Mean.npy, Std.npy). MoMask's tokenizer training: batch 256 of 64-frame windows, motions shorter
# than the window left out; the evaluation keeps 40 <= T < 200 frames, at most 196.
_target_: datamodules.MotionDataModule
data_dir: ${paths.data_dir}/HumanML3D
feature_dim: 263
fps: 20.0
batch_size: 256
num_workers: auto            # min(4, CPUs available - 1): 1 on 2 cores; an integer sets it
mode: window
window_length: 64
short_windows: drop
min_length: 40
max_length: 196
drop_longer_than: 199
pad_multiple: ${model.downsampling_ratio}
seed: ${seed}
mmap: false                  # true: read motions from memory-mapped files instead of RAM (~4.3 GB)
resident: auto               # train split on the training device where it fits (<= half the free GPU
                             # memory), batches gathered there: the loader's batches, without workers;
                             # true / false: always / never
on_bad_file: error
