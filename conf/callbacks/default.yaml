checkpoint:
  every_n_train_steps: 20    # last.ckpt this often, at the end and on SIGTERM (the one it replaces: previous.ckpt); the best by `monitor` after each validation
  monitor: val/mpjpe_mm
progress_bar: rich           # rich | tqdm | none
num_render_motions: 4        # validation motions drawn as skeletons in TensorBoard
extra: []                    # more Lightning callbacks: [{_target_: my.module.Callback, arg: value}]
