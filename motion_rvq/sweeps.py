"""Hydra callbacks for `motion-rvq-train -m`: the sweep reports its jobs and fails if any did."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig


def job_statuses(sweep_dir: str | Path) -> dict[str, str]:
    """{job dir name: status} for every job directory of a sweep ("missing" without metrics.json)."""
    statuses = {}
    for job in sorted(Path(sweep_dir).iterdir(), key=lambda p: (len(p.name), p.name)):
        if not job.is_dir() or not (job / ".hydra").is_dir():
            continue
        try:
            statuses[job.name] = json.loads((job / "metrics.json").read_text()).get("status", "unknown")
        except (OSError, ValueError):
            statuses[job.name] = "missing"
    return statuses


class SweepStatus(Callback):
    """At the end of a multirun: one line per failed job and a count; exit code 1 when any job
    failed (the basic sweeper would otherwise stop at the first failure, or hide it)."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        if not sweep_dir.is_dir():
            return
        statuses = job_statuses(sweep_dir)
        failed = {job: s for job, s in statuses.items() if s != "completed"}
        done = len(statuses) - len(failed)
        print(
            f"sweep {sweep_dir}: {done} of {len(statuses)} jobs completed"
            + (
                f", {len(failed)} not: " + ", ".join(f"{j} ({s})" for j, s in failed.items())
                if failed
                else ""
            )
        )
        if failed:
            print(
                f"  see {sweep_dir}/<job>/metrics.json and error.log; rerun the same command to resume",
                file=sys.stderr,
            )
            sys.exit(1)
