"""Stick figures of motion: still images for TensorBoard (GIF/MP4 rendering builds on these)."""

from __future__ import annotations

import numpy as np

from motion_rvq.features import get_skeleton

GT_COLOR, RECON_COLOR = "#1f77b4", "#d62728"


def _figure_to_rgb(fig) -> np.ndarray:
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    return rgba[..., :3].copy()


def draw_comparison(
    ground_truth: list[np.ndarray],
    reconstruction: list[np.ndarray],
    skeleton: str = "smpl22",
    frames_per_motion: int = 4,
    names: list[str] | None = None,
) -> np.ndarray:
    """An RGB image (H, W, 3) uint8: per motion a row of `frames_per_motion` side views, ground
    truth (blue) under the reconstruction (red).

    ground_truth, reconstruction: lists of (T, J, 3) joint positions in metres (Y up).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    chains = get_skeleton(skeleton).kinematic_chains
    rows = max(len(ground_truth), 1)
    fig, axes = plt.subplots(
        rows, frames_per_motion, figsize=(2.0 * frames_per_motion, 2.4 * rows), squeeze=False, dpi=72
    )
    for r, (gt, rec) in enumerate(zip(ground_truth, reconstruction, strict=True)):
        steps = np.linspace(0, len(gt) - 1, frames_per_motion).round().astype(int)
        for c, t in enumerate(steps):
            ax = axes[r][c]
            centre = gt[t, 0, [0, 2]]
            for joints, color, width in ((gt[t], GT_COLOR, 2.5), (rec[t], RECON_COLOR, 1.2)):
                for chain in chains:
                    ax.plot(joints[list(chain), 0] - centre[0], joints[list(chain), 1], color=color, lw=width)
            ax.axhline(0.0, color="0.7", lw=0.8)
            ax.set_xlim(-1.0, 1.0)
            ax.set_ylim(-0.1, 2.0)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            title = f"t={t}" if c else f"{names[r] if names else r}  t={t}"
            ax.set_title(title, fontsize=7)
    fig.tight_layout()
    image = _figure_to_rgb(fig)
    plt.close(fig)
    return image
