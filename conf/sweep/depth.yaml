# @package _global_
# motion-rvq-train -m +sweep=depth    (the rate-distortion curve per job comes from val/mpjpe_mm_depth{k})
hydra:
  sweeper:
    params:
      model.num_quantizers: 1,2,4,6
