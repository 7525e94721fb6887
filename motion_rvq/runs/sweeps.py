"""The jobs of a `motion-rvq-train -m` sweep: where they are, what they wrote (`metrics.json`,
`.hydra/overrides.yaml`), and the Hydra callback that reports them when the sweep ends."""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from hydra.experimental.callback import Callback
from omegaconf import DictConfig


@dataclass
class Job:
    """One job directory of a sweep: its overrides and its final metrics.json."""

    name: str
    path: Path
    overrides: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    status: str = "missing"
    error: str = ""

    @property
    def failed(self) -> bool:
        """True unless the job completed (failed, missing, unreadable or still running)."""
        return self.status != "completed"

    def value(self, key: str) -> float | None:
        """A metric as a finite float, None when absent or not finite."""
        return as_number(self.metrics.get(key))


def as_number(value: Any) -> float | None:
    """`value` as a finite float (numbers, or strings that spell one), else None."""
    if isinstance(value, bool) or value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def parse_overrides(path: Path) -> dict[str, str]:
    """{key: value} from a Hydra `.hydra/overrides.yaml` (a YAML list of "key=value" strings).

    Leading `+`/`++` are dropped from the key; deletions (`~key`) become the value "<deleted>".
    """
    items = yaml.safe_load(path.read_text()) or []
    if not isinstance(items, list):
        raise ValueError(f"{path}: expected a YAML list of 'key=value' strings, got {type(items).__name__}")
    out: dict[str, str] = {}
    for item in items:
        text = str(item)
        if text.startswith("~"):
            out[text[1:].split("=", 1)[0]] = "<deleted>"
            continue
        key, sep, value = text.partition("=")
        if sep:
            out[key.lstrip("+")] = value
    return out


def rerun_hint(sweep_dir: str | Path | None = None) -> str:
    """How to continue a sweep: the same command, with `hydra.sweep.dir=` (`sweep_dir`, or the
    running sweep's) where the command line does not name it: the default one is time-stamped,
    so the same command alone would start a new sweep."""
    if sweep_dir is None:  # a job's; else the sweep's as it started (set by SweepStatus)
        from hydra.core.hydra_config import HydraConfig

        sweep_dir = SweepStatus.sweep_dir
        if sweep_dir is None and HydraConfig.initialized():
            sweep_dir = HydraConfig.get().sweep.dir
    if sweep_dir is None or any(arg.startswith("hydra.sweep.dir=") for arg in sys.argv[1:]):
        return "rerun the same command"
    return f"rerun the same command with hydra.sweep.dir={sweep_dir}"


def shorten(text: str, limit: int = 120) -> str:
    """The last non-empty line of `text` (where a traceback says what went wrong), on one line,
    cut to `limit` characters."""
    lines = [line.strip() for line in str(text).splitlines() if line.strip()]
    line = lines[-1] if lines else ""
    return line if len(line) <= limit else line[: limit - 3] + "..."


def read_job(path: Path, name: str) -> Job:
    """A Job from its directory; a missing or unreadable metrics.json gives a job marked so."""
    job = Job(name=name, path=path)
    overrides = path / ".hydra" / "overrides.yaml"
    if overrides.is_file():
        try:
            job.overrides = parse_overrides(overrides)
        except (OSError, ValueError, yaml.YAMLError) as exc:
            job.error = shorten(f"unreadable {overrides.name}: {exc}")
    metrics = path / "metrics.json"
    if not metrics.is_file():
        job.status = "missing"
        job.error = job.error or "no metrics.json (the job did not start or was killed)"
        return job
    try:
        data = json.loads(metrics.read_text())
        if not isinstance(data, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as exc:
        job.status, job.error = "unreadable", shorten(f"metrics.json: {exc}")
        return job
    job.metrics = {k: v for k, v in data.items() if k not in ("status", "error")}
    job.status = str(data.get("status", "unknown"))
    if data.get("error"):
        job.error = shorten(str(data["error"]))
    return job


def _natural_key(name: str) -> tuple:
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", name))


def find_job_dirs(sweep_dir: Path) -> list[Path]:
    """Directories under `sweep_dir` holding metrics.json or .hydra/overrides.yaml, in job
    number order; `sweep_dir` itself when it is a single run directory."""
    found = {p.parent for p in sweep_dir.rglob("metrics.json")}
    found |= {p.parent.parent for p in sweep_dir.rglob("overrides.yaml") if p.parent.name == ".hydra"}
    inner = sorted(found - {sweep_dir}, key=lambda p: _natural_key(p.relative_to(sweep_dir).as_posix()))
    return inner or sorted(found)


def sweep_jobs(sweep_dir: str | Path) -> list[Job]:
    """Every job of the sweep in job number order, read; a job is named by its directory
    relative to `sweep_dir` (a single run directory by its own name)."""
    sweep_dir = Path(sweep_dir)
    return [
        read_job(path, path.relative_to(sweep_dir).as_posix() if path != sweep_dir else path.name)
        for path in find_job_dirs(sweep_dir)
    ]


def not_completed(jobs: Sequence[Job]) -> str:
    """ "NAME (status), ..." of the jobs that did not complete."""
    return ", ".join(f"{j.name} ({j.status})" for j in jobs if j.failed)


class SweepStatus(Callback):
    """At the end of a multirun: one line per failed job and a count; exit code 1 when any job
    failed (the basic sweeper would otherwise stop at the first failure, or hide it)."""

    sweep_dir: str | None = None  # the running multirun's, also between its jobs (`rerun_hint`)

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        SweepStatus.sweep_dir = str(config.hydra.sweep.dir)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        if not sweep_dir.is_dir():
            return
        if config.hydra.job.get("config_name") == "eval":  # motion-rvq-eval -m: no metrics.json
            return evals_written(sweep_dir)
        jobs = sweep_jobs(sweep_dir)
        failed = sum(j.failed for j in jobs)
        print(
            f"sweep {sweep_dir}: {len(jobs) - failed} of {len(jobs)} jobs completed"
            + (f", {failed} not: {not_completed(jobs)}" if failed else "")
        )
        if failed:
            print(
                f"  see {sweep_dir}/<job>/metrics.json (and error.log, for errors other than a bad config); "
                f"{rerun_hint(config.hydra.sweep.dir)} to resume",
                file=sys.stderr,
            )
            sys.exit(1)


def evals_written(sweep_dir: Path) -> None:
    """The end of `motion-rvq-eval -m`: how many of its jobs wrote their eval.json (exit code 1
    when one did not)."""
    jobs = [path.parent.parent for path in sweep_dir.glob("*/.hydra/overrides.yaml")]
    missing = sorted((j.name for j in jobs if not (j / "eval.json").is_file()), key=_natural_key)
    print(
        f"sweep {sweep_dir}: {len(jobs) - len(missing)} of {len(jobs)} evals written"
        + (f"; none in {', '.join(missing)} (see its error.log)" if missing else "")
    )
    if missing:
        sys.exit(1)
