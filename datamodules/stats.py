"""Normalisation statistics (Mean.npy, Std.npy) as the HumanML3D dataset computes them."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from motion_rvq.features.layout import FeatureLayout, layout_for_dim


def compute_mean_std(
    motions: Iterable[np.ndarray], layout: FeatureLayout | None = None, eps: float = 1e-8
) -> tuple[np.ndarray, np.ndarray]:
    """Per-dim mean over every frame of `motions` ((T, D) arrays), and the std averaged within
    each feature group (root yaw velocity, root xz velocity, root height, ric, rot6d, velocity,
    contacts), so that a group shares one value, as the dataset's Std.npy does.

    Accumulates in float64 in one pass (sums and sums of squares are shifted by the first
    frame for stability). Returns float32 (D,) arrays; a zero std is raised to `eps`.
    """
    count, shift, total, total_sq = 0, None, None, None
    for motion in motions:
        x = np.asarray(motion, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"expected (T, D) motions with T >= 1, got shape {x.shape}")
        if shift is None:
            shift = x[0].copy()
            total = np.zeros_like(shift)
            total_sq = np.zeros_like(shift)
        elif x.shape[1] != shift.shape[0]:
            raise ValueError(f"motions differ in feature dim: {x.shape[1]} vs {shift.shape[0]}")
        d = x - shift
        total += d.sum(0)
        total_sq += (d * d).sum(0)
        count += x.shape[0]
    if count == 0:
        raise ValueError("no frames to compute Mean/Std from: the train split is empty")
    mean_shifted = total / count
    var = np.maximum(total_sq / count - mean_shifted**2, 0.0)
    mean = mean_shifted + shift
    std = np.sqrt(var)
    layout = layout or layout_for_dim(mean.shape[0])
    for group in layout.groups().values():
        std[group] = std[group].mean()
    return mean.astype(np.float32), np.maximum(std, eps).astype(np.float32)
