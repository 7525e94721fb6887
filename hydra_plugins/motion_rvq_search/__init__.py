"""motion-rvq's Hydra sweeper for `motion-rvq-train -m hparams_search=<name>` (Hydra looks for
plugins under the hydra_plugins namespace package and imports them at every start: this package
stays thin, the search itself is motion_rvq.runs.search)."""
