# The callbacks schema's defaults (CallbacksConfig in motion_rvq/config/schema.py):
#   checkpoint.every_n_train_steps: last.ckpt this often, at the end and on SIGTERM (the one it
#     replaces: previous.ckpt); the best by checkpoint.monitor after each validation
#   progress_bar: rich | tqdm | none
#   num_render_motions: validation motions drawn as skeletons in TensorBoard
#   extra: more Lightning callbacks: [{_target_: my.module.Callback, arg: value}]
defaults:
  - /schema/callbacks@_here_
