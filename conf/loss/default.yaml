# loss = rec + global_weight * global (root dims) + vel_weight * vel + commit_weight * commit, the
# weights at compute_rvq_loss's defaults (the loss schema reads them from motion_rvq/losses.py).
defaults:
  - /schema/loss@_here_
