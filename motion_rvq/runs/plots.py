"""The plots of a sweep summary, as PNG in the sweep directory: `mpjpe_vs_<param>.png` for a
swept parameter and `rate_distortion.png` (MPJPE against the rate of the first k layers)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from motion_rvq.atomic import atomic_write
from motion_rvq.runs.summary import MAIN_METRIC, RATE, TRAIN_METRIC, depth_curve, fmt, swept_keys
from motion_rvq.runs.sweeps import Job, as_number


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, ax: Any, path: Path, **legend: Any) -> Path:
    """The figure with a grid and a legend, written as a PNG (atomically) and closed."""
    ax.grid(alpha=0.3)
    ax.legend(**legend)
    fig.tight_layout()
    path = atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=100))
    _pyplot().close(fig)
    return path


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
    fig, ax = _pyplot().subplots(figsize=(6, 4))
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
        ax.set_xticks(sorted(set(xs)), [fmt(x) for x in sorted(set(xs))])
    else:
        ax.set_xticks(list(position.values()), values)
    failed = sum(1 for j in jobs if j.failed and key in j.overrides)
    ax.set_xlabel(key)
    ax.set_ylabel("MPJPE (mm)" if metric == MAIN_METRIC else metric)
    ax.set_title(f"{metric} vs {key}" + (f" ({failed} failed jobs not shown)" if failed else ""), fontsize=9)
    name = re.sub(r"[^A-Za-z0-9]+", "_", key).strip("_")  # no path parts of a key in the file name
    return _save(fig, ax, out_dir / f"mpjpe_vs_{name}.png", fontsize=7)


def plot_rate_distortion(jobs: Sequence[Job], out_dir: Path) -> Path | None:
    """MPJPE against the rate: the bits per second of the first k layers (from bits_per_second;
    the number of layers where a job lacks it), one line a job from val/mpjpe_mm_depth{k}, and
    each job's train-split MPJPE at its full depth as an open square."""
    curves = {j.name: (j, depth_curve(j)) for j in jobs if not j.failed and depth_curve(j)}
    if not curves:
        return None
    in_bits = all(job.value(RATE) is not None for job, _ in curves.values())
    swept = swept_keys(jobs)
    fig, ax = _pyplot().subplots(figsize=(6, 4))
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
    return _save(fig, ax, out_dir / "rate_distortion.png", fontsize=6, ncol=2 if len(curves) > 8 else 1)
