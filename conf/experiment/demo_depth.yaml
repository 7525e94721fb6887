# @package _global_
# The README's ablation: quantizer depth 1, 2, 4, 6 on the demo mocap, each job the main job's
# recipe (600 steps of batch 32), then `motion-rvq-summarize multirun/demo_depth`:
#   motion-rvq-train -m experiment=demo_depth
# Each job's metrics.json holds the held-out val/mpjpe_mm, train_split/mpjpe_mm and bits_per_second.
eval_train_split: true
hydra:
  sweeper:
    params:
      model.num_quantizers: 1,2,4,6
  sweep:
    dir: multirun/demo_depth
