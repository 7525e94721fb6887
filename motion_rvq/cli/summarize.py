"""`motion-rvq-summarize SWEEP_DIR`: one table (CSV and markdown) and a few plots for a sweep.

Reads only what the jobs wrote (`metrics.json`, `.hydra/overrides.yaml`); imports nothing of
the model or torch, so it runs anywhere the sweep directory can be read:

```
motion-rvq-summarize multirun/2025-01-01/12-00-00
python -m motion_rvq.summarize SWEEP_DIR --quiet
```

Writes SWEEP_DIR/summary.csv (every override and metric), SWEEP_DIR/summary.md (the swept
parameters and the main metrics, failed jobs marked), and PNG plots: `mpjpe_vs_<param>.png`
for each swept parameter and `rate_distortion.png` (MPJPE against the bits per second of the first k layers).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from motion_rvq.atomic import save_text_atomic
from motion_rvq.runs.plots import plot_metric_vs_param, plot_rate_distortion
from motion_rvq.runs.summary import swept_keys, table_rows, to_csv, to_markdown, to_text_table
from motion_rvq.runs.sweeps import Job, not_completed, sweep_jobs


def summarize(sweep_dir: str | Path) -> tuple[list[Job], list[Path]]:
    """Read the sweep, write summary.csv, the plots and summary.md into it.

    Returns the jobs and the written plot paths. Raises FileNotFoundError when `sweep_dir` does
    not exist or holds no job directories.
    """
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise FileNotFoundError(f"sweep directory {sweep_dir} does not exist (or is not a directory)")
    jobs = sweep_jobs(sweep_dir)
    if not jobs:
        raise FileNotFoundError(
            f"no jobs in {sweep_dir}: expected job directories holding metrics.json or .hydra/overrides.yaml "
            "(the hydra.sweep.dir of a `motion-rvq-train -m` run)"
        )
    save_text_atomic(sweep_dir / "summary.csv", to_csv(*table_rows(jobs)))
    plots = [plot_metric_vs_param(jobs, key, sweep_dir) for key in swept_keys(jobs)]
    written = [p for p in [*plots, plot_rate_distortion(jobs, sweep_dir)] if p is not None]
    save_text_atomic(sweep_dir / "summary.md", to_markdown(jobs, sweep_dir, written))
    return jobs, written


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point; exit code 0 when the summary was written, 2 when there was nothing to
    summarise."""
    parser = argparse.ArgumentParser(
        prog="motion-rvq-summarize",
        description="Gather a motion-rvq-train -m sweep into one table and plots.",
    )
    parser.add_argument("sweep_dir", type=Path, help="the sweep directory (hydra.sweep.dir)")
    parser.add_argument("--quiet", action="store_true", help="print only the summary paths")
    args = parser.parse_args(argv)
    try:
        jobs, plots = summarize(args.sweep_dir)
    except FileNotFoundError as exc:
        print(f"motion-rvq-summarize: error: {exc}", file=sys.stderr)
        return 2
    failed = sum(j.failed for j in jobs)
    if not args.quiet:
        print(to_text_table(jobs))
        print()
    print(f"summary: {args.sweep_dir / 'summary.md'} and {args.sweep_dir / 'summary.csv'}")
    print(f"plots: {', '.join(p.name for p in plots) if plots else 'none (no completed job with metrics)'}")
    print(f"{len(jobs)} jobs, {failed} failed or incomplete" + (f": {not_completed(jobs)}" if failed else ""))
    return 0
