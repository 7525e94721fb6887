# An Optuna search whose trials are the multirun's jobs (motion_rvq/runs/search.py): trial n runs
# in <hydra.sweep.dir>/n, its value is the job's final callbacks.checkpoint.monitor (val/mpjpe_mm).
# Rerun the same command with the same hydra.sweep.dir to continue a stopped search (an hparams_search
# file fixes the dir; hydra/sweeper=search alone keeps the time-stamped default: give hydra.sweep.dir).
_target_: hydra_plugins.motion_rvq_search.search_sweeper.SearchSweeper
study_name: search
storage: null            # null: sqlite:///<hydra.sweep.dir>/study.db; or any Optuna storage URL
direction: minimize
n_trials: 20             # trials to finish (completed or failed), counted over reruns
n_jobs: ${oc.select:hydra.launcher.n_jobs,1}   # trials per launch (+launcher=joblib runs them at once)
sampler: tpe             # tpe | random | grid (every combination once, in order)
seed: 0                  # trial n is drawn with seed + n: a continued search asks what an unbroken one would
max_failures: null       # no new trials once this many have failed; null: no limit
# key: search space in the override grammar, e.g. optim.lr: tag(log, interval(1e-5, 1e-3)),
# model.num_embeddings: choice(256, 512, 1024); sweeps on the command line join them, and a key
# fixed there (model.num_embeddings=512) is not searched.
params: {}
