"""Stick figures of motion: still images for TensorBoard, GIF/MP4 animations for people."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from motion_rvq.features import get_skeleton

GT_COLOR, RECON_COLOR = "#1f77b4", "#d62728"


def _figure_to_rgb(fig) -> np.ndarray:
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    return rgba[..., :3].copy()


def _row_view(
    motions: list[np.ndarray], frames: np.ndarray, centres: np.ndarray, aspect: float
) -> tuple[float, float, float]:
    """(half-width, bottom, top) of the side views of one row, in the motions' units: every
    joint of every motion at `frames` (x relative to that frame's centre) inside, with a margin,
    and the height / width ratio of the panels (`aspect`), so that no panel is cut or shrunk.

    motions: (T, J, 3) each (Y up); frames: (F,) frame indices; centres: (F,) the x of each view.
    """
    poses = np.stack([m[np.minimum(frames, len(m) - 1)] for m in motions])  # (M, F, J, 3)
    x = np.abs(poses[..., 0] - centres[None, :, None])
    y = poses[..., 1]
    size = max(float(np.ptp(motions[0][frames][..., 1])), 1e-6)  # the body's height, as a scale
    margin = 0.08 * size
    half = max(float(x.max()) + margin, 0.45 * size)
    bottom = min(float(y.min()), 0.0) - margin
    top = float(y.max()) + margin
    if top - bottom < 2 * half * aspect:
        top = bottom + 2 * half * aspect
    else:
        half = (top - bottom) / (2 * aspect)
    return half, bottom, top


def draw_comparison(
    ground_truth: list[np.ndarray],
    reconstruction: list[np.ndarray],
    skeleton: str = "smpl22",
    frames_per_motion: int = 4,
    names: list[str] | None = None,
) -> np.ndarray:
    """An RGB image (H, W, 3) uint8: per motion a row of `frames_per_motion` side views, ground
    truth (blue, thick) under the reconstruction (red), with a legend; sized to be read at the
    size TensorBoard shows it. Each row's views are wide and tall enough for both motions, so a
    reconstruction that drifts away stays in the picture (each view is centred on both).

    ground_truth, reconstruction: lists of (T, J, 3) joint positions (Y up; metres for SMPL-22).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    chains = [list(c) for c in get_skeleton(skeleton).kinematic_chains]
    rows = max(len(ground_truth), 1)
    panel_w, panel_h = 2.1, 2.7  # inches: figures a little taller than wide
    legend_h = 0.6
    fig, axes = plt.subplots(
        rows,
        frames_per_motion,
        figsize=(panel_w * frames_per_motion + 0.5, panel_h * rows + legend_h),
        squeeze=False,
        dpi=100,
    )
    for r, (gt, rec) in enumerate(zip(ground_truth, reconstruction, strict=True)):
        gt, rec = np.asarray(gt, dtype=np.float64), np.asarray(rec, dtype=np.float64)
        steps = np.linspace(0, len(gt) - 1, frames_per_motion).round().astype(int)
        both = np.stack([gt[steps, :, 0], rec[np.minimum(steps, len(rec) - 1), :, 0]])  # (2, F, J)
        centres = (both.min(axis=(0, 2)) + both.max(axis=(0, 2))) / 2  # each view follows both
        half, bottom, top = _row_view([gt, rec], steps, centres, panel_h / panel_w)
        for c, t in enumerate(steps):
            ax = axes[r][c]
            for joints, color, width in (
                (gt[t], GT_COLOR, 4.0),
                (rec[min(t, len(rec) - 1)], RECON_COLOR, 2.2),
            ):
                for chain in chains:
                    ax.plot(
                        joints[chain, 0] - centres[c],
                        joints[chain, 1],
                        color=color,
                        lw=width,
                        solid_capstyle="round",
                    )
            ax.axhline(0.0, color="0.6", lw=1.2)
            ax.set_xlim(-half, half)
            ax.set_ylim(bottom, top)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            for spine in ax.spines.values():
                spine.set_color("0.85")
            ax.set_title(f"frame {t}", fontsize=12, color="0.25")
        axes[r][0].set_ylabel(names[r] if names else f"motion {r}", fontsize=14)
    handles = [
        Line2D([], [], color=GT_COLOR, lw=4.0, label="ground truth"),
        Line2D([], [], color=RECON_COLOR, lw=2.2, label="reconstruction"),
    ]
    fig.legend(handles=handles, loc="upper center", ncol=2, fontsize=14, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - legend_h / fig.get_figheight()), h_pad=1.0, w_pad=0.6)
    image = _figure_to_rgb(fig)
    plt.close(fig)
    return image


# ----------------------------------------------------------------------------- animation


def skeleton_for_joints(num_joints: int) -> str:
    """The skeleton name of a motion with `num_joints` joints (22 -> smpl22, 21 -> kit21)."""
    for name in ("smpl22", "kit21"):
        if len(get_skeleton(name).joint_names) == num_joints:
            return name
    raise ValueError(f"{num_joints} joints: expected 22 (HumanML3D, smpl22) or 21 (KIT-ML, kit21)")


def _grid_segments(low: np.ndarray, high: np.ndarray, spacing: float, floor: float) -> np.ndarray:
    """Floor grid lines (L, 2, 3) in plot coordinates (x, z, vertical y) at multiples of
    `spacing` inside [low, high] (data x and z), so the grid stays fixed to the world."""
    xs = np.arange(np.ceil(low[0] / spacing), np.floor(high[0] / spacing) + 1) * spacing
    zs = np.arange(np.ceil(low[1] / spacing), np.floor(high[1] / spacing) + 1) * spacing
    along_z = [[(x, low[1], floor), (x, high[1], floor)] for x in xs]
    along_x = [[(low[0], z, floor), (high[0], z, floor)] for z in zs]
    return np.asarray(along_z + along_x, dtype=np.float64).reshape(-1, 2, 3)


class _Panel:
    """One 3D axes drawing one or more motions (T, J, 3) as stick figures, artists reused."""

    def __init__(self, ax, motions: list[np.ndarray], colors: list[str], chains, title: str, follow: bool):
        from mpl_toolkits.mplot3d.art3d import Line3DCollection

        self.ax, self.motions, self.follow = ax, motions, follow
        stacked = np.concatenate([m.reshape(-1, 3) for m in motions])
        self.floor = float(stacked[:, 1].min())
        self.height = max(float(np.ptp(stacked[:, 1])), 1e-6)
        self.half = 0.75 * self.height  # half-width of the followed view around the root
        low, high = stacked[:, [0, 2]].min(0), stacked[:, [0, 2]].max(0)
        margin = self.half if follow else 0.25 * self.height
        self.low, self.high = low - margin, high + margin
        self.spacing = 0.5 * 10 ** np.floor(np.log10(self.height))  # 0.5 m for people in metres
        self.grid = Line3DCollection(self._grid(self.low, self.high), colors="0.8", linewidths=0.6)
        ax.add_collection3d(self.grid)
        self.lines = [
            [ax.plot([], [], [], color=color, lw=2.0 if i == 0 else 1.4)[0] for _ in chains]
            for i, color in enumerate(colors)
        ]
        self.chains = [list(c) for c in chains]
        if not follow:
            span = float(max(self.high - self.low))
            centre = (self.low + self.high) / 2
            self._set_limits(centre, span / 2)
        ax.set_zlim(self.floor, self.floor + 1.1 * self.height)
        ax.set_box_aspect((1, 1, 1.1 * self.height / (2 * self.half)) if follow else None)
        ax.view_init(elev=20, azim=-60)
        ax.set_axis_off()
        self.title = ax.set_title(title, fontsize=8)

    def _grid(self, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        return _grid_segments(low, high, float(self.spacing), self.floor)

    def _set_limits(self, centre: np.ndarray, half: float) -> None:
        self.ax.set_xlim(centre[0] - half, centre[0] + half)
        self.ax.set_ylim(centre[1] - half, centre[1] + half)

    def update(self, t: int) -> None:
        """Pose every motion of the panel at frame t (clamped to each motion's length)."""
        for lines, motion in zip(self.lines, self.motions, strict=True):
            joints = motion[min(t, len(motion) - 1)]
            for line, chain in zip(lines, self.chains, strict=True):
                # data (x, y up, z) -> plot axes (x, z, vertical y)
                line.set_data_3d(joints[chain, 0], joints[chain, 2], joints[chain, 1])
        if self.follow:
            root = self.motions[0][min(t, len(self.motions[0]) - 1), 0]
            self._set_limits(root[[0, 2]], self.half)
            self.grid.set_segments(self._grid(root[[0, 2]] - self.half, root[[0, 2]] + self.half))


def animate_motions(
    motions: list[np.ndarray],
    out_path: str | Path,
    fps: float = 20.0,
    titles: list[str] | None = None,
    skeleton: str | None = None,
    overlay: bool = False,
    follow: bool = True,
    mp4: bool = True,
    dpi: int = 60,
) -> list[Path]:
    """Write an animated GIF (always) and an MP4 (when ffmpeg is on PATH and `mp4`) of stick
    figures over a floor grid, one frame per motion frame.

    motions: (T, J, 3) joint positions (Y up), e.g. [ground_truth, reconstruction]; drawn in
    panels side by side, or all in one panel when `overlay` (ground truth blue, others red).
    follow: the camera follows the first motion's root; else fixed bounds over the whole motion.
    Returns the written paths (GIF first). The files are written beside and renamed into place.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.animation import FFMpegWriter, PillowWriter

    if not motions:
        raise ValueError("animate_motions: no motion to draw")
    motions = [np.asarray(m, dtype=np.float64) for m in motions]
    for i, m in enumerate(motions):
        if m.ndim != 3 or m.shape[-1] != 3 or len(m) < 1:
            raise ValueError(f"motion {i} has shape {m.shape}: expected (T, J, 3) joint positions")
    chains = get_skeleton(skeleton or skeleton_for_joints(motions[0].shape[1])).kinematic_chains
    titles = titles or [f"motion {i}" for i in range(len(motions))]
    colors = [GT_COLOR, RECON_COLOR, "#2ca02c", "#9467bd"]
    groups = [(motions, [colors[min(i, len(colors) - 1)] for i in range(len(motions))], " / ".join(titles))]
    if not overlay:
        groups = [([m], [colors[min(i, len(colors) - 1)]], titles[i]) for i, m in enumerate(motions)]
    fig = plt.figure(figsize=(3.2 * len(groups), 3.4), dpi=dpi)
    panels = [
        _Panel(fig.add_subplot(1, len(groups), i + 1, projection="3d"), ms, cs, chains, title, follow)
        for i, (ms, cs, title) in enumerate(groups)
    ]
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.9, wspace=0)
    num_frames = max(len(m) for m in motions)
    # a frame counter keeps every frame distinct (GIF writers merge identical frames)
    counter = fig.text(0.01, 0.01, "", fontsize=7, color="0.3")

    def draw(t: int) -> None:
        for panel in panels:
            panel.update(t)
        counter.set_text(f"{t + 1}/{num_frames}  {t / fps:.2f} s")

    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    gif = out_path if out_path.suffix.lower() == ".gif" else out_path.with_suffix(".gif")  # X.GIF as typed
    targets = [(gif, PillowWriter(fps=fps))]
    if mp4 and FFMpegWriter.isAvailable():
        targets.append((out_path.with_suffix(".mp4"), FFMpegWriter(fps=fps, codec="libx264")))
    written = []
    try:
        for path, writer in targets:
            tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
            try:
                with writer.saving(fig, str(tmp), dpi):
                    for t in range(num_frames):
                        draw(t)
                        writer.grab_frame()
                os.replace(tmp, path)
            finally:
                tmp.unlink(missing_ok=True)
            written.append(path)
    finally:
        plt.close(fig)
    return written
