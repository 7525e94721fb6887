# @package _global_
# motion-rvq-train -m +sweep=loss_weights    (3 x 2 = 6 jobs)
hydra:
  sweeper:
    params:
      loss.vel_weight: 0,1,2
      loss.global_weight: 0,1.5
