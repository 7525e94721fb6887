"""A sweep's jobs as tables: summary.csv (every override and metric), summary.md (the swept
parameters and the main metrics, failed jobs marked, the best MPJPE in bold) and a short table
for the terminal."""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from motion_rvq.runs.sweeps import Job, as_number

MAIN_METRIC = "val/mpjpe_mm"
TRAIN_METRIC = "train_split/mpjpe_mm"  # the same measure on the train split (metrics.json, eval_train_split)
RATE = "bits_per_second"
HEAD_METRICS = ("val/mpjpe_mm", TRAIN_METRIC, RATE, "val/rec", "val/loss")
_DEPTH = re.compile(r"^val/mpjpe_mm_depth(\d+)$")
_LAYER = re.compile(r"^val/(usage|perplexity)_q(\d+)$")


def override_keys(jobs: Sequence[Job]) -> list[str]:
    """Every override key, in the order the jobs first name them."""
    return list(dict.fromkeys(k for job in jobs for k in job.overrides))


def swept_keys(jobs: Sequence[Job]) -> list[str]:
    """The override keys whose value differs between jobs (or is absent from some)."""
    keys = override_keys(jobs)
    return [k for k in keys if len({job.overrides.get(k) for job in jobs}) > 1]


def _metric_order(key: str) -> tuple:
    if key in HEAD_METRICS:
        return (0, HEAD_METRICS.index(key), 0, key)
    if m := _DEPTH.match(key):
        return (1, int(m.group(1)), 0, key)
    if m := _LAYER.match(key):
        return (2, int(m.group(2)), m.group(1) != "usage", key)
    return (3 if key.startswith("val/") else 4 if key.startswith("train/") else 5, 0, 0, key)


def metric_keys(jobs: Sequence[Job]) -> list[str]:
    """All metric keys: the main ones, depth MPJPEs, per-layer usage/perplexity, then the rest."""
    keys = {k for job in jobs for k in job.metrics if k != "step"}
    return sorted(keys, key=_metric_order)


def depth_curve(job: Job) -> list[tuple[int, float]]:
    """[(number of layers, MPJPE mm)] from val/mpjpe_mm_depth{k}, by k."""
    points = [(int(m.group(1)), job.value(key)) for key in job.metrics if (m := _DEPTH.match(key))]
    return sorted((k, value) for k, value in points if value is not None)


def table_rows(jobs: Sequence[Job]) -> tuple[list[str], list[dict[str, Any]]]:
    """The CSV table: columns (job, overrides, status, error, step, metrics) and one row a job."""
    overrides, metrics = override_keys(jobs), metric_keys(jobs)
    columns = ["job", *overrides, "status", "error", "step", *metrics]
    rows = []
    for job in jobs:
        row: dict[str, Any] = {"job": job.name, "status": job.status, "error": job.error}
        row.update({k: job.overrides.get(k, "") for k in overrides})
        row["step"] = job.metrics.get("step", "")
        row.update({k: job.metrics.get(k, "") for k in metrics})
        rows.append(row)
    return columns, rows


def to_csv(columns: Sequence[str], rows: Sequence[dict[str, Any]]) -> str:
    """The rows as CSV text with a header line."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def fmt(value: Any, digits: int = 2) -> str:
    """A table cell: integers as such, other numbers to `digits` decimals (small ones in e notation)."""
    number = as_number(value)
    if number is None:
        return "" if value in (None, "") else str(value)
    if float(number).is_integer() and abs(number) < 1e6:
        return str(int(number))
    return f"{number:.{digits}f}" if abs(number) >= 0.01 else f"{number:.2e}"


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def best_job(jobs: Sequence[Job]) -> Job | None:
    """The completed job with the lowest val/mpjpe_mm."""
    scored = [j for j in jobs if not j.failed and j.value(MAIN_METRIC) is not None]
    return min(scored, key=lambda j: j.value(MAIN_METRIC)) if scored else None


def _compact_columns(jobs: Sequence[Job]) -> list[tuple[str, Any]]:
    """(header, function of a job giving its cell) of the markdown / printed table."""
    columns: list[tuple[str, Any]] = [("job", lambda j: j.name)]
    columns += [(k, lambda j, k=k: j.overrides.get(k, "")) for k in swept_keys(jobs)]
    columns += [
        ("status", lambda j: j.status if not j.failed else f"**{j.status.upper()}**"),
        ("step", lambda j: fmt(j.metrics.get("step"))),
    ]
    present = {k for j in jobs for k in j.metrics}
    columns += [(k, lambda j, k=k: fmt(j.metrics.get(k))) for k in HEAD_METRICS if k in present]
    for kind in ("usage", "perplexity"):
        keys = [k for k in metric_keys(jobs) if (m := _LAYER.match(k)) and m.group(1) == kind]
        if keys:
            columns.append(
                (
                    f"val/{kind} per layer",
                    lambda j, keys=keys: " / ".join(fmt(j.metrics[k]) for k in keys if k in j.metrics),
                )
            )
    depth = {len(depth_curve(j)) for j in jobs} - {0}
    if depth:
        columns.append(("val/mpjpe_mm by depth", lambda j: " / ".join(fmt(v, 1) for _, v in depth_curve(j))))
    columns.append(("error", lambda j: j.error))
    return columns


def to_markdown(jobs: Sequence[Job], sweep_dir: Path, plots: Sequence[Path]) -> str:
    """summary.md: constant overrides, the table of the swept parameters and main metrics
    (failed jobs in bold capitals with their error, the best MPJPE in bold), and the plots."""
    columns = _compact_columns(jobs)
    best = best_job(jobs)
    failed = [j for j in jobs if j.failed]
    lines = [f"# Sweep summary: {sweep_dir.name}", ""]
    lines.append(
        f"{len(jobs)} jobs, {len(jobs) - len(failed)} completed, {len(failed)} failed or incomplete."
    )
    if best is not None:
        lines.append(f"Best {MAIN_METRIC}: job {best.name} ({fmt(best.value(MAIN_METRIC))}).")
    constant = [k for k in override_keys(jobs) if k not in swept_keys(jobs)]
    if constant:
        lines += ["", "Same for every job: " + ", ".join(f"`{k}={jobs[0].overrides[k]}`" for k in constant)]
    lines += ["", "| " + " | ".join(_md_cell(h) for h, _ in columns) + " |"]
    lines.append("|" + "|".join("---" for _ in columns) + "|")
    for job in jobs:
        cells = [_md_cell(cell(job)) for _, cell in columns]
        if job is best:
            i = [h for h, _ in columns].index(MAIN_METRIC)
            cells[i] = f"**{cells[i]}**"
        lines.append("| " + " | ".join(cells) + " |")
    if plots:
        lines += [""] + [f"![{p.stem}]({p.name})" for p in plots]
    return "\n".join(lines) + "\n"


def to_text_table(jobs: Sequence[Job], max_width: int = 40) -> str:
    """A short fixed-width table for the terminal: job, swept parameters, status, main metrics."""
    columns = [c for c in _compact_columns(jobs) if c[0] not in ("error",) and "per layer" not in c[0]]
    header = [h for h, _ in columns]
    body = [[str(cell(j)).replace("**", "")[:max_width] for _, cell in columns] for j in jobs]
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in [header, *body]
    )
