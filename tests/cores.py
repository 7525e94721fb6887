"""How many cores a test's processes may use: this process's (its affinity), divided among the
pytest-xdist workers that share them (pyproject's addopts run the suite in workers)."""

from __future__ import annotations

import os


def worker_cores() -> int:
    """This worker's share of the cores (all of them outside pytest-xdist)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    return max(1, len(os.sched_getaffinity(0)) // max(workers, 1))


def cores_each(processes: int) -> int:
    """The cores for each of `processes` processes a test runs at once, as if each were a machine
    (a node, a SLURM job) of its own: its part of this worker's share."""
    return max(1, worker_cores() // processes)
