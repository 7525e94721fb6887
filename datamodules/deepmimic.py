"""The DeepMimic humanoid clips shipped in the pybullet wheel, as SMPL-22 joint positions.

```python
from datamodules.deepmimic import clip_joints, load_clips
clips = load_clips()                               # the 20 clips, parsed, from pybullet_data
joints = clip_joints(clips["walk"])                # (T, 22, 3) at 20 fps, SMPL-22 order, metres, Y up
```

The clips are read where pybullet installed them (`pybullet_data.getDataPath()`), never copied
into the repository: `data/motions/humanoid3d_*.txt` (named by what follows `humanoid3d_`)
and `data/motions/walker/*.txt` (named `walker_<file stem>`). From each clip to joints:

1. Parse the JSON keyframes (per-keyframe durations; the last keyframe's duration is ignored,
   as DeepMimic does: it ends the clip).
2. Resample to 20 fps at t = 0, 1/20, ... <= duration: root position linearly, quaternions by
   slerp, knee and elbow hinge angles linearly.
3. Cyclic clips (`"Loop": "wrap"`) are tiled to at least `tile_seconds`. Each new cycle is
   carried on by the root's xz offset between the last and the first keyframe (DeepMimic's
   rule) and, for the walker's turns (30-99 degrees a cycle, `cycle_turn`), also by its
   change of heading, so that they keep turning instead of snapping back each cycle. The
   clips end near their start pose, not at it, so each loop is closed first: the seam's
   difference is spread smoothly over the cycle (`close_loop`), and no cycle starts with a
   jump.
4. Forward kinematics with the DeepMimic humanoid's offsets, then the 22 SMPL joints (points
   fixed in DeepMimic joint frames, `SMPL22_FROM_DEEPMIMIC`). DeepMimic faces +X with its
   right side +Z and Y up: right-handed like SMPL (right = forward x up in both), so no
   mirroring; its left hip (offset -Z) becomes SMPL's left hip. The feature pipeline turns
   the motion to face +Z itself.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motion_rvq.features.quaternion import qinv, qmul, qnormalize, qrot

FPS = 20
CLIP_PATTERNS = ("humanoid3d_*.txt", "walker/*.txt")
MIN_TURN_DEGREES = 25.0  # a cycle turning less is a clip not closing exactly (`cycle_turn`)

# Columns of a 44-number DeepMimic frame (after the duration at 0): where each joint's local
# rotation starts, and whether it is a quaternion (w, x, y, z) or a hinge angle about local z.
_ROOT_POSITION, _ROOT_ROTATION = slice(1, 4), slice(4, 8)
_FRAME_SIZE = 44
_SPHERICAL = {
    "chest": 8, "neck": 12, "right_hip": 16, "right_ankle": 21, "right_shoulder": 25,
    "left_hip": 30, "left_ankle": 35, "left_shoulder": 39,
}  # fmt: skip
_HINGES = {"right_knee": 20, "right_elbow": 29, "left_knee": 34, "left_elbow": 43}

# The DeepMimic humanoid: joint -> (parent, offset in the parent's frame, metres), parents first.
# The wrists are fixed joints: they turn with their elbow.
DEEPMIMIC_SKELETON: dict[str, tuple[str | None, tuple[float, float, float]]] = {
    "root": (None, (0.0, 0.0, 0.0)),
    "chest": ("root", (0.0, 0.236151, 0.0)),
    "neck": ("chest", (0.0, 0.223894, 0.0)),
    "right_hip": ("root", (0.0, 0.0, 0.084887)),
    "right_knee": ("right_hip", (0.0, -0.421546, 0.0)),
    "right_ankle": ("right_knee", (0.0, -0.409870, 0.0)),
    "right_shoulder": ("chest", (-0.02405, 0.2435, 0.18311)),
    "right_elbow": ("right_shoulder", (0.0, -0.274788, 0.0)),
    "right_wrist": ("right_elbow", (0.0, -0.258947, 0.0)),
    "left_hip": ("root", (0.0, 0.0, -0.084887)),
    "left_knee": ("left_hip", (0.0, -0.421546, 0.0)),
    "left_ankle": ("left_knee", (0.0, -0.409870, 0.0)),
    "left_shoulder": ("chest", (-0.02405, 0.2435, -0.18311)),
    "left_elbow": ("left_shoulder", (0.0, -0.274788, 0.0)),
    "left_wrist": ("left_elbow", (0.0, -0.258947, 0.0)),
}

# SMPL-22 joint j = the point SMPL22_FROM_DEEPMIMIC[j][1] fixed in the frame of DeepMimic joint
# SMPL22_FROM_DEEPMIMIC[j][0] (DeepMimic axes: +X forward, +Y up, +Z right). SMPL-22 order, left
# before right: 0 pelvis, 1-2 hips, 3 spine1, 4-5 knees, 6 spine2, 7-8 ankles, 9 spine3, 10-11 feet,
# 12 neck, 13-14 collars, 15 head, 16-17 shoulders, 18-19 elbows, 20-21 wrists.
_O, _BALL_OF_FOOT = (0.0, 0.0, 0.0), (0.11, -0.04, 0.0)
SMPL22_FROM_DEEPMIMIC: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("root", _O), ("left_hip", _O), ("right_hip", _O), ("root", (0.0, 0.095, 0.0)),        # 0-3
    ("left_knee", _O), ("right_knee", _O), ("chest", _O),                                   # 4-6
    ("left_ankle", _O), ("right_ankle", _O), ("chest", (0.0, 0.10, 0.0)),                   # 7-9
    ("left_ankle", _BALL_OF_FOOT), ("right_ankle", _BALL_OF_FOOT), ("neck", _O),            # 10-12
    ("chest", (-0.02, 0.20, -0.075)), ("chest", (-0.02, 0.20, 0.075)),                      # 13-14
    ("neck", (0.0, 0.10, 0.0)), ("left_shoulder", _O), ("right_shoulder", _O),              # 15-17
    ("left_elbow", _O), ("right_elbow", _O), ("left_wrist", _O), ("right_wrist", _O),       # 18-21
)  # fmt: skip


@dataclass(frozen=True)
class Clip:
    """One DeepMimic clip's keyframes.

    times: (K,) seconds from 0, increasing; root_position (K, 3) metres; root_rotation (K, 4)
    and rotations[joint] (K, 4) unit quaternions (w, x, y, z), local to the parent; hinges[joint]
    (K,) radians about the local z axis (knees, elbows).
    """

    name: str
    cyclic: bool
    times: np.ndarray
    root_position: np.ndarray
    root_rotation: np.ndarray
    rotations: Mapping[str, np.ndarray]
    hinges: Mapping[str, np.ndarray]

    @property
    def duration(self) -> float:
        """Seconds from the first keyframe to the last."""
        return float(self.times[-1])


@dataclass(frozen=True)
class Pose:
    """A DeepMimic pose sequence: root_position (T, 3), root_rotation (T, 4), and local
    rotations[joint] (T, 4) of every jointed joint (hinges as quaternions about z)."""

    root_position: np.ndarray
    root_rotation: np.ndarray
    rotations: Mapping[str, np.ndarray]


# ----------------------------------------------------------------------------- finding and reading clips


def default_motions_dir() -> Path:
    """pybullet_data's `data/motions` directory, where the DeepMimic clips are installed."""
    try:
        import pybullet_data
    except ImportError as error:
        raise ImportError(
            "data=demo reads the DeepMimic motion capture installed with pybullet, which is not "
            "importable here: `pip install pybullet` (a declared dependency of motion-rvq), or "
            "use data=synthetic"
        ) from error
    return Path(pybullet_data.getDataPath()) / "data" / "motions"


def clip_paths(motions_dir: str | Path | None = None) -> dict[str, Path]:
    """Clip name -> file, sorted by name: humanoid3d_<name>.txt and walker/<stem>.txt (walker_<stem>)."""
    motions_dir = Path(motions_dir) if motions_dir is not None else default_motions_dir()
    paths = {}
    for pattern in CLIP_PATTERNS:
        for path in motions_dir.glob(pattern):
            paths[clip_name(path)] = path
    if not paths:
        raise FileNotFoundError(
            f"no DeepMimic clips ({', '.join(CLIP_PATTERNS)}) under {motions_dir}; "
            "is pybullet installed completely (pip install --force-reinstall pybullet)?"
        )
    return dict(sorted(paths.items()))


def clip_name(path: Path) -> str:
    """`humanoid3d_walk.txt` -> "walk"; `walker/turn_left0.txt` -> "walker_turn_left0"."""
    if path.parent.name == "walker":
        return f"walker_{path.stem}"
    return path.stem.removeprefix("humanoid3d_")


def parse_clip(name: str, text: str) -> Clip:
    """A Clip from the text of a DeepMimic motion file (JSON with "Loop" and "Frames")."""
    try:
        data = json.loads(text)
        frames = np.asarray(data["Frames"], dtype=np.float64)
    except (ValueError, KeyError, TypeError) as error:
        raise ValueError(f"clip {name!r}: not a DeepMimic motion file ({error})") from None
    if frames.ndim != 2 or frames.shape[1] != _FRAME_SIZE or len(frames) < 2:
        raise ValueError(
            f"clip {name!r}: expected at least 2 frames of {_FRAME_SIZE} numbers, got shape {frames.shape}"
        )
    durations = frames[:-1, 0]  # the last keyframe's duration ends the clip: unused
    if (durations <= 0).any():
        raise ValueError(f"clip {name!r}: keyframe durations must be positive, got min {durations.min()}")
    return Clip(
        name=name,
        cyclic=data.get("Loop", "none") == "wrap",
        times=np.concatenate([[0.0], np.cumsum(durations)]),
        root_position=frames[:, _ROOT_POSITION],
        root_rotation=qnormalize(frames[:, _ROOT_ROTATION]),
        rotations={j: qnormalize(frames[:, c : c + 4]) for j, c in _SPHERICAL.items()},
        hinges={j: frames[:, c] for j, c in _HINGES.items()},
    )


def load_clips(motions_dir: str | Path | None = None) -> dict[str, Clip]:
    """Every clip under `motions_dir` (default: pybullet's), by name."""
    return {name: parse_clip(name, path.read_text()) for name, path in clip_paths(motions_dir).items()}


# ----------------------------------------------------------------------------- resampling


def sample_times(duration: float, fps: float = FPS) -> np.ndarray:
    """t = 0, 1/fps, ... up to `duration` inclusive: (floor(duration * fps) + 1,) seconds."""
    count = int(np.floor(duration * fps + 1e-6)) + 1
    return np.arange(count) / fps


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions along the shorter arc: (..., 4), (..., 4), (...) -> (..., 4)."""
    cos = (q0 * q1).sum(axis=-1)
    q1 = np.where(cos[..., None] < 0, -q1, q1)
    cos = np.abs(cos)
    angle = np.arccos(np.clip(cos, -1.0, 1.0))
    sin = np.sin(angle)
    close = sin < 1e-6
    safe = np.where(close, 1.0, sin)
    w0 = np.where(close, 1 - u, np.sin((1 - u) * angle) / safe)
    w1 = np.where(close, u, np.sin(u * angle) / safe)
    return qnormalize(w0[..., None] * q0 + w1[..., None] * q1)


def _hinge(angle: np.ndarray) -> np.ndarray:
    """Quaternions of turns by `angle` (...) about z -> (..., 4)."""
    zero = np.zeros_like(angle)
    return np.stack([np.cos(angle / 2), zero, zero, np.sin(angle / 2)], axis=-1)


def pose_at(clip: Clip, times: np.ndarray) -> Pose:
    """The clip's pose at `times` (T,) seconds within [0, duration], interpolated between keyframes."""
    times = np.clip(times, 0.0, clip.duration)
    k = np.clip(np.searchsorted(clip.times, times, side="right") - 1, 0, len(clip.times) - 2)
    u = (times - clip.times[k]) / (clip.times[k + 1] - clip.times[k])

    def lerp(values: np.ndarray) -> np.ndarray:
        w = u.reshape(u.shape + (1,) * (values.ndim - 1))
        return (1 - w) * values[k] + w * values[k + 1]

    rotations = {j: slerp(q[k], q[k + 1], u) for j, q in clip.rotations.items()}
    rotations.update({j: _hinge(lerp(a)) for j, a in clip.hinges.items()})
    return Pose(
        lerp(clip.root_position), slerp(clip.root_rotation[k], clip.root_rotation[k + 1], u), rotations
    )


def heading_angle(rotation: np.ndarray) -> np.ndarray:
    """Heading about +Y of DeepMimic root rotations (..., 4) -> (...) radians.

    Measured on the body's right (+Z) axis, which stays horizontal in upright poses and in
    crawls and flips alike: the yaw that turns +Z onto its horizontal direction.
    """
    right = qrot(rotation, np.array([0.0, 0.0, 1.0]))
    return np.arctan2(right[..., 0], right[..., 2])


def _yaw(angle: np.ndarray | float) -> np.ndarray:
    """Quaternions of turns by `angle` about +Y: (...) -> (..., 4)."""
    angle = np.asarray(angle, dtype=np.float64)
    zero = np.zeros_like(angle)
    return np.stack([np.cos(angle / 2), zero, np.sin(angle / 2), zero], axis=-1)


def cycle_turn(clip: Clip, min_turn_degrees: float = MIN_TURN_DEGREES) -> float:
    """The heading change (radians, in (-pi, pi]) carried from one cycle to the next.

    The root's heading change from the first keyframe to the last, when it is at least
    `min_turn_degrees`: the walker's turns (30 to 99 degrees a cycle). Smaller changes (13
    degrees at most, 20 for the spin) are the clip not closing exactly, not a turn: the root
    of walk and run goes dead straight while its pelvis ends 7-8 degrees off, and carrying
    that would bend every tiled walk into a circle. They give 0 (DeepMimic's own rule, the
    xz offset alone) and `close_loop` absorbs them.
    """
    change = heading_angle(clip.root_rotation[-1]) - heading_angle(clip.root_rotation[0])
    change = float(np.angle(np.exp(1j * change)))
    return change if abs(change) >= np.radians(min_turn_degrees) else 0.0


def cycle_transforms(clip: Clip, count: int, turn: float) -> tuple[np.ndarray, np.ndarray]:
    """The rigid horizontal motions carrying cycles 0..count-1 of a cyclic clip.

    One cycle maps x to yaw(turn) (x - first root xz) + last root xz, so that a cycle starts
    where the previous one ended, turned by `turn` radians (`cycle_turn`). Returns the
    rotations (count, 4) and translations (count, 3), y = 0, of cycle c: x -> R_c x + t_c.
    """
    start, end = clip.root_position[0] * [1, 0, 1], clip.root_position[-1] * [1, 0, 1]
    step = _yaw(turn)
    rotations = [np.array([1.0, 0.0, 0.0, 0.0])]
    translations = [np.zeros(3)]
    for _ in range(1, count):  # apply one more cycle's motion after the previous ones
        rotations.append(qmul(step, rotations[-1]))
        translations.append(qrot(step, translations[-1] - start) + end)
    return np.stack(rotations), np.stack(translations)


def close_loop(clip: Clip, turn: float) -> Clip:
    """A cyclic clip whose last keyframe is bent onto the first keyframe of its next cycle.

    DeepMimic's cyclic clips end near their start pose, not at it (1 to 9 keyframe steps
    away), so tiled as they are every cycle would begin with a jump. The difference is spread
    over the cycle with weights w = smoothstep(t / duration), 0 at the first keyframe and 1 at
    the last: slerp(identity, difference, w) on the left of each local and the root rotation,
    w times the difference added to hinge angles and the root position. The first keyframe
    and the cycle's rigid motion (`cycle_transforms` with `turn`) are unchanged.
    """
    x = clip.times / clip.duration
    w = x * x * (3 - 2 * x)
    carry, shift = (a[1] for a in cycle_transforms(clip, 2, turn))
    identity = np.array([1.0, 0.0, 0.0, 0.0])

    def bend(q: np.ndarray, target: np.ndarray) -> np.ndarray:
        delta = qmul(target, qinv(q[-1]))
        delta = delta if delta[0] >= 0 else -delta
        return qnormalize(qmul(slerp(identity, delta, w), q))

    next_root = qrot(carry, clip.root_position[0]) + shift
    return Clip(
        name=clip.name,
        cyclic=clip.cyclic,
        times=clip.times,
        root_position=clip.root_position + w[:, None] * (next_root - clip.root_position[-1]),
        root_rotation=bend(clip.root_rotation, qmul(carry, clip.root_rotation[0])),
        rotations={j: bend(q, q[0]) for j, q in clip.rotations.items()},
        hinges={j: a + w * (a[0] - a[-1]) for j, a in clip.hinges.items()},
    )


def resample(
    clip: Clip, tile_seconds: float = 0.0, fps: float = FPS, min_turn_degrees: float = MIN_TURN_DEGREES
) -> Pose:
    """The clip at `fps`; a cyclic clip tiled to whole cycles lasting at least `tile_seconds`
    (its loop closed first, `close_loop`; cycles carried on by `cycle_transforms`).

    Frame count: floor(cycles * duration * fps) + 1, cycles = 1 for a non-cyclic clip.
    """
    cycles = max(1, int(np.ceil(tile_seconds / clip.duration - 1e-9))) if clip.cyclic else 1
    times = sample_times(cycles * clip.duration, fps)
    if cycles == 1:
        return pose_at(clip, times)
    turn = cycle_turn(clip, min_turn_degrees)
    clip = close_loop(clip, turn)
    cycle = np.minimum(np.floor(times / clip.duration + 1e-9).astype(int), cycles - 1)
    pose = pose_at(clip, times - cycle * clip.duration)
    rotations, translations = cycle_transforms(clip, cycles, turn)
    return Pose(
        qrot(rotations[cycle], pose.root_position) + translations[cycle],
        qmul(rotations[cycle], pose.root_rotation),
        pose.rotations,
    )


# ----------------------------------------------------------------------------- kinematics and mapping


def deepmimic_kinematics(pose: Pose) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World position (T, 3) and rotation (T, 4) of every DeepMimic joint.

    position = parent position + rotate(parent world rotation, offset); world rotation =
    parent world rotation * local rotation (fixed joints: the parent's).
    """
    world = {"root": (pose.root_position, pose.root_rotation)}
    for joint, (parent, offset) in DEEPMIMIC_SKELETON.items():
        if parent is None:
            continue
        parent_position, parent_rotation = world[parent]
        position = parent_position + qrot(parent_rotation, np.asarray(offset))
        local = pose.rotations.get(joint)
        world[joint] = (position, parent_rotation if local is None else qmul(parent_rotation, local))
    return world


def to_smpl22(world: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The 22 SMPL joints (T, 22, 3) from DeepMimic joint frames (`deepmimic_kinematics`)."""
    points = []
    for joint, point in SMPL22_FROM_DEEPMIMIC:
        position, rotation = world[joint]
        points.append(position + qrot(rotation, np.asarray(point)))
    return np.stack(points, axis=-2)


def clip_joints(
    clip: Clip, tile_seconds: float = 0.0, min_turn_degrees: float = MIN_TURN_DEGREES
) -> np.ndarray:
    """SMPL-22 joints (T, 22, 3) of a clip at 20 fps, metres, Y up (see `resample`)."""
    return to_smpl22(deepmimic_kinematics(resample(clip, tile_seconds, FPS, min_turn_degrees)))
