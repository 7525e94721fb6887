"""Normalisation statistics (Mean.npy, Std.npy) as the HumanML3D dataset computes them."""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np

from motion_rvq.features.layout import FeatureLayout, layout_for_dim

log = logging.getLogger(__name__)


def compute_mean_std(
    motions: Iterable[np.ndarray], layout: FeatureLayout | None = None, eps: float = 1e-8
) -> tuple[np.ndarray, np.ndarray]:
    """Per-dim mean over every frame of `motions` ((T, D) arrays), and the std averaged within
    each feature group (root yaw velocity, root xz velocity, root height, ric, rot6d, velocity,
    contacts), so that a group shares one value, as the dataset's Std.npy does.

    Accumulates in float64 in one pass (sums and sums of squares are shifted by the first
    frame for stability). Returns float32 (D,) arrays; a group whose std is 0 (at most `eps`: its
    features are constant) gets 1, with a warning naming it.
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
    constant = []
    for name, group in layout.groups().items():
        std[group] = std[group].mean()
        if std[group].max() <= eps:  # e.g. foot contacts that never change in a small data set
            std[group] = 1.0
            constant.append(f"{name} (dims {group.start}-{group.stop - 1})")
    if constant:
        log.warning(
            "the train split's %s features never change: their std is set to 1 (divided by about 0, "
            "any other value would come out huge)",
            ", ".join(constant),
        )
    return mean.astype(np.float32), np.maximum(std, eps).astype(np.float32)
