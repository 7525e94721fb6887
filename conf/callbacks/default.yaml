checkpoint:
  every_n_train_steps: 20    # last.ckpt this often and at the end; the best by `monitor` after each validation
  monitor: val/mpjpe_mm
progress_bar: rich           # rich | tqdm | none
num_render_motions: 4        # validation motions drawn as skeletons in TensorBoard
