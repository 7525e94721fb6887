"""A 1-D Gaussian filter with the semantics of `scipy.ndimage.gaussian_filter1d(mode="nearest")`.

scipy is not a dependency of the project; HumanML3D smooths the facing direction with that
function, so this reproduces it: the kernel is exp(-x^2 / (2 sigma^2)) for integer x in
[-radius, radius], radius = int(truncate * sigma + 0.5), normalised to sum 1, and the signal is
extended past each end by repeating its edge value.
"""

from __future__ import annotations

import numpy as np


def gaussian_kernel1d(sigma: float, truncate: float = 4.0) -> np.ndarray:
    """The normalised Gaussian weights, (2 * radius + 1,) float64."""
    if sigma <= 0:
        raise ValueError(f"sigma={sigma}: the Gaussian filter needs sigma > 0")
    radius = int(truncate * sigma + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    weights = np.exp(-0.5 * (x / sigma) ** 2)
    return weights / weights.sum()


def gaussian_filter1d(x: np.ndarray, sigma: float, *, axis: int = -1, truncate: float = 4.0) -> np.ndarray:
    """Smooth `x` along `axis` with a Gaussian of std `sigma` samples, edges held ("nearest").

    x: any shape, float -> same shape, float64.
    """
    weights = gaussian_kernel1d(sigma, truncate)
    radius = len(weights) // 2
    moved = np.moveaxis(np.asarray(x, dtype=np.float64), axis, -1)
    pad = [(0, 0)] * (moved.ndim - 1) + [(radius, radius)]
    windows = np.lib.stride_tricks.sliding_window_view(np.pad(moved, pad, mode="edge"), len(weights), axis=-1)
    return np.moveaxis(windows @ weights, -1, axis)
