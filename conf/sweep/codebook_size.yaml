# @package _global_
# motion-rvq-train -m +sweep=codebook_size
hydra:
  sweeper:
    params:
      model.num_embeddings: 256,512,1024
