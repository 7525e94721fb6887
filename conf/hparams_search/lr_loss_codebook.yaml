# @package _global_
# An Optuna search for the lowest val/mpjpe_mm over the learning rate, the loss weights and the
# codebook size; every other override goes to every trial:
#   motion-rvq-train -m hparams_search=lr_loss_codebook [data=... trainer.max_steps=...]
# Trial n runs in multirun/lr_loss_codebook/n; rerun the same command to continue a stopped search.
# At the end: the best trial's command line, also in multirun/lr_loss_codebook/best_trial.yaml.
defaults:
  - override /hydra/sweeper: search

hydra:
  sweep:
    dir: multirun/${hydra.sweeper.study_name}
  sweeper:
    study_name: lr_loss_codebook
    n_trials: 20
    params:
      optim.lr: tag(log, interval(3e-5, 3e-3))
      loss.global_weight: interval(0, 3)
      loss.vel_weight: interval(0, 4)
      loss.commit_weight: tag(log, interval(0.002, 0.2))
      model.num_embeddings: choice(256, 512, 1024)
