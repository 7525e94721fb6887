checkpoint:
  every_n_train_steps: 100   # last.ckpt (and the best by val/mpjpe_mm) this often, and at the end
  monitor: val/mpjpe_mm
progress_bar: rich           # rich | tqdm | none
num_render_motions: 4        # validation motions drawn as skeletons in TensorBoard
