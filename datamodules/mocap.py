"""Motion capture files (BVH, joint arrays) to SMPL-22 joints in metres, Y up, at a chosen frame rate.

```python
from datamodules.mocap import ReadOptions, read_source
motion = read_source(Path("take01.bvh"), ReadOptions(fps=20.0))
motion.joints                                   # (T, 22, 3) metres, Y up, right-handed, 20 fps
motion.info                                     # frame rate, frames, units, up axis, joint map ...
```

One file, step by step:

1. Read it. `.bvh`: `datamodules.bvh` (hierarchy, channels, forward kinematics: joint positions
   in the file's units). `.npy`: joint positions (T, J, 3). `.npz`: `joints` or `positions`
   (T, J, 3), optional `fps` and `names`. Arrays without names are in SMPL-22 order when
   J == 22 and need `joint_names` otherwise; arrays without `fps` need `source_fps`.
2. Map the rig's joints onto the 22 SMPL joints (`datamodules.joint_maps`).
3. The up axis: Y or Z, whichever the pelvis-to-head direction is closest to in more frames
   (frames where it is closest to X or points down count for neither; a file mostly lying
   down needs `up`), or given. Z up becomes Y up by a rotation about X
   ((x, y, z) -> (x, z, -y)), so a right-handed file stays right-handed.
4. The units: those that make the body's height (the path ankle-knee-hip-pelvis-spine-neck-head,
   both legs averaged, mean over frames) closest to 1.45 m on a log scale, among metres,
   centimetres, millimetres and inches (and, for the `cmu` map, the CMU conversions' own unit,
   1/0.45 inch), or given. Joints that coincide (a bone of length 0) are refused: the features'
   rotations need every bone to have a direction.
5. Resample to `fps`. The file's rate is 1 / Frame Time (BVH) or `fps`, rounded to an integer
   when within 0.05% of one (frame times are written with few digits: 0.008333 s is 120 fps).
   When the file's rate is an integer multiple k of `fps`, every k-th frame is taken (as
   HumanML3D does); otherwise the positions are interpolated linearly in time at t = i / fps,
   i = 0, 1, ... within the file's duration.
"""

from __future__ import annotations

import math
import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datamodules import joint_maps
from datamodules.joint_maps import SMPL22_NAMES, JointMap, ResolvedMap
from datamodules.npy import MotionDataError
from motion_rvq.features import SMPL22_SKELETON

SUFFIXES = (".bvh", ".npy", ".npz")
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": 0.0254 / 0.45}
AUTO_UNITS = ("m", "cm", "mm", "inch")  # plus "cmu" for the cmu map
REFERENCE_HEIGHT = 1.45  # metres, ankle to head along the skeleton (SMPL and the demo's body: 1.45-1.48)
FPS_SNAP = 5e-4  # a rate within this fraction of an integer is that integer
MIN_BONE = 1e-4  # metres: shorter mean bone lengths are coincident joints
_HEIGHT_PATH = (0, 3, 6, 9, 12, 15)  # pelvis, spine1-3, neck, head
_LEGS = ((7, 4, 1), (8, 5, 2))  # ankle, knee, hip; left, right


class BadSourceFile(MotionDataError):
    """A source file that cannot be prepared; str(e) is one line naming the file."""


@dataclass(frozen=True)
class ReadOptions:
    """How files are read: the output `fps`; `joint_map` None for auto; `units` / `up` "auto" or
    given; `source_fps` / `joint_names` for arrays that lack them."""

    fps: float = 20.0
    joint_map: JointMap | None = None
    units: str = "auto"
    up: str = "auto"
    source_fps: float | None = None
    joint_names: tuple[str, ...] | None = None


@dataclass
class SourceMotion:
    """A file's SMPL-22 joints (T, 22, 3) metres, Y up, at `fps`, and what was found reading it."""

    joints: np.ndarray
    fps: float
    joint_map: ResolvedMap
    info: dict[str, Any] = field(default_factory=dict)


def find_sources(src: Path, exclude: Sequence[Path] = ()) -> list[Path]:
    """Every .bvh/.npy/.npz file under `src` (suffixes in any case), sorted by relative path;
    hidden files and directories (a leading ".") and anything under `exclude` are left out."""
    src = Path(src)
    excluded = [Path(os.path.abspath(p)) for p in exclude]
    found = []
    for root, dirs, files in os.walk(src):
        here = Path(os.path.abspath(root))
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and here / d not in excluded)
        found += [
            Path(root) / f for f in files if not f.startswith(".") and Path(f).suffix.lower() in SUFFIXES
        ]
    return sorted(found, key=lambda p: p.relative_to(src).as_posix())


def read_source(path: Path, options: ReadOptions, label: str | None = None) -> SourceMotion:
    """One file as SMPL-22 joints (see the module docstring); BadSourceFile, BVHError or
    JointMapError, one line naming `label` (default: the path), when it cannot be used."""
    label = label or os.fspath(path)
    suffix = path.suffix.lower()
    if suffix == ".bvh":
        positions, names, source_fps = _read_bvh(path)
    else:
        positions, names, source_fps = _read_array(path, suffix, options, label)
    frames = len(positions)
    if frames < 2:
        raise BadSourceFile(f"{label}: {frames} frame(s); expected at least 2")
    if not (math.isfinite(source_fps) and source_fps > 0):
        raise BadSourceFile(f"{label}: frame rate {source_fps!r}; expected a number > 0")
    fps = snap_fps(source_fps)
    mapped = joint_maps.resolve(options.joint_map, names, label)
    joints = mapped.apply(positions)
    if not np.isfinite(joints).all():
        t, j = np.argwhere(~np.isfinite(joints).all(axis=-1))[0]
        raise BadSourceFile(f"{label}: frame {t}, SMPL joint {SMPL22_NAMES[j]}: not finite; expected numbers")
    up = options.up if options.up != "auto" else detect_up(joints, label)
    joints = to_y_up(joints, up)
    units = options.units if options.units != "auto" else detect_units(joints, mapped.name)
    joints = joints * UNITS[units]
    _check_bones(joints, mapped, label)
    out, resampling = resample(joints, fps, options.fps)
    info = {
        "format": suffix[1:],
        "fps": _number(source_fps),
        "frames": frames,
        "duration": _number(frames / fps),
        "units": units,
        "metres_per_unit": UNITS[units],
        "height_m": round(float(body_height(joints)), 4),
        "up": up,
        "resampling": resampling,
        "output_frames": len(out),
    }
    return SourceMotion(out, options.fps, mapped, info)


def _read_bvh(path: Path) -> tuple[np.ndarray, list[str], float]:
    from datamodules.bvh import forward_kinematics, read_bvh  # here: arrays need no BVH code

    bvh = read_bvh(path)
    positions, _ = forward_kinematics(bvh)
    return positions, list(bvh.names), float(bvh.fps)


def _read_array(
    path: Path, suffix: str, options: ReadOptions, label: str
) -> tuple[np.ndarray, list[str], float]:
    names, fps = None, None
    try:
        loaded = np.load(path, allow_pickle=False)
        if suffix == ".npz":
            with loaded:
                keys = sorted(loaded.files)
                key = next((k for k in ("joints", "positions") if k in keys), None)
                if key is None:
                    raise BadSourceFile(
                        f"{label}: no 'joints' or 'positions' array; expected one, found {keys}"
                    )
                array = loaded[key]
                if "fps" in keys:
                    fps = _scalar(loaded["fps"], label, "fps")
                if "names" in keys:
                    names = [  # byte strings too (np.savez of a bytes array, MATLAB or HDF5 exports)
                        n.decode("utf-8", "replace") if isinstance(n, bytes) else str(n)
                        for n in np.asarray(loaded["names"]).reshape(-1)
                    ]
        else:
            array = loaded
    except BadSourceFile:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise BadSourceFile(
            f"{label}: not a readable {suffix} file ({' '.join(str(error).split())[:120]})"
        ) from None
    if array.ndim != 3 or array.shape[-1] != 3 or array.dtype.kind not in "fiu":
        raise BadSourceFile(
            f"{label}: expected joint positions of shape (T, J, 3) as numbers, got shape {array.shape} dtype {array.dtype}"
        )
    positions = np.asarray(array, dtype=np.float64)
    count = positions.shape[1]
    names = names or (list(options.joint_names) if options.joint_names else None)
    if names is None and count == len(SMPL22_NAMES):
        names = list(SMPL22_NAMES)
    if names is None or len(names) != count:
        given = "" if names is None else f" ({len(names)} names given)"
        raise BadSourceFile(
            f"{label}: {count} joints without {count} names{given}; expected 22 joints in SMPL-22 order, "
            "a 'names' array in the .npz, or --joint-names a,b,..."
        )
    fps = fps if fps is not None else options.source_fps
    if fps is None:
        raise BadSourceFile(f"{label}: no frame rate; expected an 'fps' entry in the .npz or --source-fps")
    return positions, names, fps


def _scalar(value: np.ndarray, label: str, key: str) -> float:
    value = np.asarray(value)
    if value.size != 1 or value.dtype.kind not in "fiu" or not float(value.reshape(())) > 0:
        raise BadSourceFile(f"{label}: '{key}' must be one number > 0, got {value!r:.60}")
    return float(value.reshape(()))


def _number(x: float) -> float:
    return float(round(x, 6))


def snap_fps(fps: float) -> float:
    """`fps` (> 0) rounded to an integer when within FPS_SNAP of one (relative)."""
    nearest = round(fps)
    return float(nearest) if nearest >= 1 and abs(fps - nearest) <= FPS_SNAP * fps else float(fps)


def detect_up(joints: np.ndarray, label: str) -> str:
    """ "y" or "z": the axis the pelvis-to-head direction is closest to in more frames."""
    direction = joints[:, 15] - joints[:, 0]
    largest = np.abs(direction).argmax(axis=-1)
    positive = np.take_along_axis(direction, largest[:, None], axis=-1)[:, 0] > 0
    votes = {"y": int((positive & (largest == 1)).sum()), "z": int((positive & (largest == 2)).sum())}
    if votes["y"] == votes["z"]:
        mean = np.round(direction.mean(axis=0), 3).tolist()
        raise BadSourceFile(
            f"{label}: cannot tell the up axis (pelvis to head is along +Y in {votes['y']} frames, +Z in "
            f"{votes['z']}, mean {mean}); expected --up y or --up z"
        )
    return max(votes, key=votes.get)


def to_y_up(joints: np.ndarray, up: str) -> np.ndarray:
    """Positions with `up` ("y" or "z") as Y up, by a proper rotation."""
    if up == "y":
        return joints
    return np.stack([joints[..., 0], joints[..., 2], -joints[..., 1]], axis=-1)


def body_height(joints: np.ndarray) -> float:
    """Mean over frames of the ankle-knee-hip-pelvis-spine-neck-head path length (legs averaged)."""
    spine = np.linalg.norm(np.diff(joints[:, _HEIGHT_PATH], axis=1), axis=-1).sum(axis=-1)
    legs = [np.linalg.norm(np.diff(joints[:, [*leg, 0]], axis=1), axis=-1).sum(axis=-1) for leg in _LEGS]
    return float((spine + (legs[0] + legs[1]) / 2).mean())


def detect_units(joints: np.ndarray, map_name: str) -> str:
    """The unit that makes `body_height` closest to REFERENCE_HEIGHT (log scale)."""
    height = body_height(joints)
    candidates = AUTO_UNITS + (("cmu",) if map_name == "cmu" else ())
    if not height > 0:
        return "m"
    return min(candidates, key=lambda u: abs(math.log(height * UNITS[u] / REFERENCE_HEIGHT)))


def _check_bones(joints: np.ndarray, mapped: ResolvedMap, label: str) -> None:
    parents = SMPL22_SKELETON.parents
    lengths = np.linalg.norm(joints[:, 1:] - joints[:, list(parents[1:])], axis=-1).mean(axis=0)
    short = np.flatnonzero(lengths < MIN_BONE)
    if short.size:
        j = int(short[0]) + 1
        p = parents[j]
        raise BadSourceFile(
            f"{label}: SMPL joints {SMPL22_NAMES[p]!r} and {SMPL22_NAMES[j]!r} coincide under joint map "
            f"{mapped.name!r} ({mapped.points[p]} and {mapped.points[j]}); expected distinct points: map one "
            "of them to a point between two joints (--joint-map map.yaml)"
        )


def resample(joints: np.ndarray, source_fps: float, fps: float) -> tuple[np.ndarray, str]:
    """(T, ...) at `source_fps` -> at `fps`: every k-th frame when source_fps = k * fps, else
    linear interpolation at t = i / fps within the duration. Returns the frames and how."""
    ratio = source_fps / fps
    k = round(ratio)
    if k >= 1 and abs(ratio - k) <= 1e-9 * ratio:
        return (joints, "none") if k == 1 else (joints[::k], f"every {_ordinal(k)} frame")
    count = math.floor((len(joints) - 1) / ratio + 1e-9) + 1
    u = np.arange(count) * ratio
    i = np.minimum(np.floor(u).astype(np.int64), len(joints) - 2)
    w = (u - i).reshape(-1, *([1] * (joints.ndim - 1)))
    return (1.0 - w) * joints[i] + w * joints[i + 1], "linear interpolation"


def _ordinal(k: int) -> str:
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"{k}{suffix}"
