"""The Hydra sweeper `hydra/sweeper=search` (conf/hydra/sweeper/search.yaml): an Optuna study
whose trials are the jobs of a multirun. Nothing heavy is imported here: Hydra imports this
module at every start of every command; Optuna and the search come in when a search runs."""

from __future__ import annotations

from typing import Any

from hydra.plugins.sweeper import Sweeper


class SearchSweeper(Sweeper):
    """Its keyword arguments are the sweeper config's keys (see motion_rvq.runs.search.Settings)."""

    def __init__(self, **settings: Any) -> None:
        self.settings = settings
        self.hydra_context: Any = None
        self.config: Any = None
        self.launcher: Any = None

    def setup(self, *, hydra_context: Any, task_function: Any, config: Any) -> None:
        """Keep the context and the composed config; start the configured launcher."""
        from hydra.core.plugins import Plugins

        self.hydra_context, self.config = hydra_context, config
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config
        )

    def sweep(self, arguments: list[str]) -> Any:
        """Run the search over the sweeper's params and the command line's `arguments`."""
        from motion_rvq.runs.search import run_search

        return run_search(self, arguments)
