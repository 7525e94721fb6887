"""`motion-rvq-summarize SWEEP_DIR`: one table (CSV and markdown) and a few plots for a sweep.

Reads only what the jobs wrote (`metrics.json`, `.hydra/overrides.yaml`); imports nothing of
the model or torch, so it runs anywhere the sweep directory can be read:

```
motion-rvq-summarize multirun/2025-01-01/12-00-00
python -m motion_rvq.summarize SWEEP_DIR --quiet
```

Writes SWEEP_DIR/summary.csv (every override and metric), SWEEP_DIR/summary.md (the swept
parameters and the main metrics, failed jobs marked), and PNG plots: `mpjpe_vs_<param>.png`
for each swept parameter and `rate_distortion.png` (MPJPE against the number of layers).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from datamodules.io import atomic_write, save_text_atomic

MAIN_METRIC = "val/mpjpe_mm"
TRAIN_METRIC = "train_split/mpjpe_mm"  # the same measure on the train split (metrics.json, eval_train_split)
RATE = "bits_per_second"
HEAD_METRICS = ("val/mpjpe_mm", TRAIN_METRIC, RATE, "val/rec", "val/loss")
ERROR_CHARS = 120
_DEPTH = re.compile(r"^val/mpjpe_mm_depth(\d+)$")
_LAYER = re.compile(r"^val/(usage|perplexity)_q(\d+)$")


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


# ----------------------------------------------------------------------------- reading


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


def shorten(text: str, limit: int = ERROR_CHARS) -> str:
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


def collect_jobs(sweep_dir: Path) -> list[Job]:
    """Every job of the sweep, read."""
    return [
        read_job(path, path.relative_to(sweep_dir).as_posix() if path != sweep_dir else path.name)
        for path in find_job_dirs(sweep_dir)
    ]


# ----------------------------------------------------------------------------- table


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


def _layer_keys(jobs: Sequence[Job], kind: str) -> list[str]:
    keys = {k for job in jobs for k in job.metrics if (m := _LAYER.match(k)) and m.group(1) == kind}
    return sorted(keys, key=_metric_order)


def depth_curve(job: Job) -> list[tuple[int, float]]:
    """[(number of layers, MPJPE mm)] from val/mpjpe_mm_depth{k}, by k."""
    points = []
    for key in job.metrics:
        if (m := _DEPTH.match(key)) and (value := job.value(key)) is not None:
            points.append((int(m.group(1)), value))
    return sorted(points)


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


def _fmt(value: Any, digits: int = 2) -> str:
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
        ("step", lambda j: _fmt(j.metrics.get("step"))),
    ]
    present = {k for j in jobs for k in j.metrics}
    columns += [(k, lambda j, k=k: _fmt(j.metrics.get(k))) for k in HEAD_METRICS if k in present]
    for kind in ("usage", "perplexity"):
        keys = _layer_keys(jobs, kind)
        if keys:
            columns.append(
                (
                    f"val/{kind} per layer",
                    lambda j, keys=keys: " / ".join(_fmt(j.metrics[k]) for k in keys if k in j.metrics),
                )
            )
    depth = {len(depth_curve(j)) for j in jobs} - {0}
    if depth:
        columns.append(("val/mpjpe_mm by depth", lambda j: " / ".join(_fmt(v, 1) for _, v in depth_curve(j))))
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
        lines.append(f"Best {MAIN_METRIC}: job {best.name} ({_fmt(best.value(MAIN_METRIC))}).")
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


# ----------------------------------------------------------------------------- plots


def _safe_name(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", key).strip("_")


def _save_figure(fig: Any, path: Path) -> Path:
    return atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=100))


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_metric_vs_param(
    jobs: Sequence[Job], key: str, out_dir: Path, metric: str = MAIN_METRIC
) -> Path | None:
    """`metric` against override `key`, one line per combination of the other swept parameters.
    Non-numeric values are categories, in order of first appearance. None when nothing to plot."""
    scored = [j for j in jobs if not j.failed and j.value(metric) is not None and key in j.overrides]
    if not scored:
        return None
    others = [k for k in swept_keys(jobs) if k != key]
    values = list(dict.fromkeys(j.overrides[key] for j in scored))
    numeric = all(as_number(v) is not None for v in values)
    position = {v: (as_number(v) if numeric else i) for i, v in enumerate(values)}
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    groups: dict[str, list[Job]] = {}
    for job in scored:
        label = ", ".join(f"{k.split('.')[-1]}={job.overrides.get(k, '-')}" for k in others)
        groups.setdefault(label, []).append(job)
    for label, members in groups.items():
        members = sorted(members, key=lambda j: position[j.overrides[key]])
        xs = [position[j.overrides[key]] for j in members]
        ys = [j.value(metric) for j in members]
        line = ax.plot(xs, ys, marker="o", label=f"{label} held out" if label else "held out (val)")[0]
        train = [(x, j.value(TRAIN_METRIC)) for x, j in zip(xs, members, strict=True)]
        train = [(x, y) for x, y in train if y is not None]
        if metric == MAIN_METRIC and train:
            ax.plot(
                *zip(*train, strict=True),
                marker="s",
                linestyle="--",
                color=line.get_color(),
                label=f"{label} train split" if label else "train split",
            )
    if numeric:
        xs = [p for p in position.values() if p is not None]
        if min(xs) > 0 and max(xs) / min(xs) >= 10:
            ax.set_xscale("log", base=2)
        ax.set_xticks(sorted(set(xs)), [_fmt(x) for x in sorted(set(xs))])
    else:
        ax.set_xticks(list(position.values()), values)
    failed = sum(1 for j in jobs if j.failed and key in j.overrides)
    ax.set_xlabel(key)
    ax.set_ylabel("MPJPE (mm)" if metric == MAIN_METRIC else metric)
    ax.set_title(f"{metric} vs {key}" + (f" ({failed} failed jobs not shown)" if failed else ""), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = _save_figure(fig, out_dir / f"mpjpe_vs_{_safe_name(key)}.png")
    plt.close(fig)
    return path


def plot_rate_distortion(jobs: Sequence[Job], out_dir: Path) -> Path | None:
    """MPJPE against the rate: the bits per second of the first k layers (from bits_per_second;
    the number of layers where a job lacks it), one line a job from val/mpjpe_mm_depth{k}, and
    each job's train-split MPJPE at its full depth as an open square."""
    curves = {j.name: (j, depth_curve(j)) for j in jobs if not j.failed and depth_curve(j)}
    if not curves:
        return None
    in_bits = all(job.value(RATE) is not None for job, _ in curves.values())
    swept = swept_keys(jobs)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, (job, points) in curves.items():
        per_layer = job.value(RATE) / len(points) if in_bits else 1.0
        label = name + "".join(f" {k.split('.')[-1]}={job.overrides.get(k, '-')}" for k in swept)
        xs = [k * per_layer for k, _ in points]
        line = ax.plot(xs, [v for _, v in points], marker="o", label=label)[0]
        if (train := job.value(TRAIN_METRIC)) is not None:
            ax.plot([xs[-1]], [train], marker="s", fillstyle="none", linestyle="none", color=line.get_color())
    if not in_bits:
        ax.set_xticks(sorted({k for _, points in curves.values() for k, _ in points}))
    ax.set_xlabel("bits per second (first k layers decoded)" if in_bits else "layers decoded (depth)")
    ax.set_ylabel("MPJPE (mm)")
    title = "rate-distortion: val MPJPE by layers decoded"
    if any(job.value(TRAIN_METRIC) is not None for job, _ in curves.values()):
        title += "; squares: train split, all layers"
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2 if len(curves) > 8 else 1)
    fig.tight_layout()
    path = _save_figure(fig, out_dir / "rate_distortion.png")
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- entry point


def summarize(sweep_dir: str | Path) -> tuple[list[Job], list[Path]]:
    """Read the sweep, write summary.csv, the plots and summary.md into it.

    Returns the jobs and the written plot paths. Raises FileNotFoundError when `sweep_dir` does
    not exist or holds no job directories.
    """
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise FileNotFoundError(f"sweep directory {sweep_dir} does not exist (or is not a directory)")
    jobs = collect_jobs(sweep_dir)
    if not jobs:
        raise FileNotFoundError(
            f"no jobs in {sweep_dir}: expected job directories holding metrics.json or .hydra/overrides.yaml "
            "(the hydra.sweep.dir of a `motion-rvq-train -m` run)"
        )
    columns, rows = table_rows(jobs)
    save_text_atomic(sweep_dir / "summary.csv", to_csv(columns, rows))
    plots = [plot_metric_vs_param(jobs, key, sweep_dir) for key in swept_keys(jobs)]
    plots.append(plot_rate_distortion(jobs, sweep_dir))
    written = [p for p in plots if p is not None]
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
    failed = [j for j in jobs if j.failed]
    if not args.quiet:
        print(to_text_table(jobs))
        print()
    print(f"summary: {args.sweep_dir / 'summary.md'} and {args.sweep_dir / 'summary.csv'}")
    print(f"plots: {', '.join(p.name for p in plots) if plots else 'none (no completed job with metrics)'}")
    print(
        f"{len(jobs)} jobs, {len(failed)} failed or incomplete"
        + (": " + ", ".join(f"{j.name} ({j.status})" for j in failed) if failed else "")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
