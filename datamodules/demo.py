"""Real motion capture for data=demo: the DeepMimic clips (`datamodules.deepmimic`) as a dataset.

```python
from datamodules.demo import build_demo_dataset
data_dir = build_demo_dataset("data/demo")         # HumanML3D layout, cached (datamodules.cache)
```

Each clip, resampled to 20 fps, its cyclic clips tiled to at least `tile_seconds` and mapped to
the 22 SMPL joints (`datamodules.deepmimic.clip_joints`), becomes motions:

1. Sequences longer than `max_frames` are cut into consecutive, non-overlapping windows of
   random lengths in [min_frames, max_frames] (seeded per clip); a tail shorter than
   `min_frames` is dropped. Overlap would add nothing: a tiled clip repeats itself, and
   windows of random lengths start at different phases of the cycle anyway. Shorter
   sequences stay whole, the short non-cyclic kick (31 frames) included: HumanML3D keeps
   motions of every length on disk and its loader filters them (the datamodule's
   `min_length`, 40 by default, drops the kick unless lowered).
2. Each motion gets a mirrored copy `M<name>` (`mirror_joints`), as HumanML3D does, in the
   same split as its original.

Splits are by clip, so no val/test window is a copy of a train window (a tiled clip repeats).
The trade-off: with 20 clips a split leaves few val/test clips, so the default picks them by
hand, each with a close relative in train: val = walker_turn_left1 and dance_b (train has
walker_turn_left0 and dance_a), test = walker_turn_right1 and getup_faceup (train has
walker_turn_right0 and getup_facedown); the other 16 clips train. Val/test thus
measure reconstruction of unseen takes of seen kinds of motion, not of unseen kinds.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from datamodules import deepmimic
from datamodules.cache import MotionSet, build_cached, fingerprint_files
from datamodules.deepmimic import FPS, MIN_TURN_DEGREES, Clip, clip_joints
from motion_rvq.features import mirror_joints

BUILDER_NAME = "demo"
BUILDER_VERSION = 1
DEFAULT_VAL_CLIPS = ("walker_turn_left1", "dance_b")
DEFAULT_TEST_CLIPS = ("walker_turn_right1", "getup_faceup")


def source_fingerprint(paths: Sequence[Path], motions_dir: Path) -> str:
    """sha256 over the clips' names (relative to `motions_dir`), sizes and contents."""
    return fingerprint_files(sorted(paths), root=motions_dir)


def window_bounds(
    num_frames: int, min_frames: int, max_frames: int, rng: np.random.Generator
) -> list[tuple[int, int]]:
    """[start, stop) windows of a sequence: the whole of it up to `max_frames`; otherwise
    consecutive windows of random lengths in [min_frames, max_frames], a shorter tail dropped."""
    if num_frames <= max_frames:
        return [(0, num_frames)]
    bounds, start = [], 0
    while num_frames - start >= min_frames:
        length = min(int(rng.integers(min_frames, max_frames + 1)), num_frames - start)
        bounds.append((start, start + length))
        start += length
    return bounds


def clip_motions(
    clip: Clip, *, tile_seconds: float, min_frames: int, max_frames: int, seed: int, min_turn_degrees: float
) -> dict[str, np.ndarray]:
    """The motions cut from one clip: "<clip>_<k>" -> (T, 22, 3), in order."""
    joints = clip_joints(clip, tile_seconds, min_turn_degrees)
    rng = np.random.default_rng([seed, zlib.crc32(clip.name.encode())])
    windows = window_bounds(len(joints), min_frames, max_frames, rng)
    return {f"{clip.name}_{k:02d}": joints[a:b] for k, (a, b) in enumerate(windows)}


def make_demo_motions(
    clips: Mapping[str, Clip],
    *,
    mirror: bool,
    val_clips: Sequence[str],
    test_clips: Sequence[str],
    **cut: Any,
) -> MotionSet:
    """Every clip's motions (`clip_motions(clip, **cut)`) and their mirrors `M<name>`, split by clip."""
    unknown = sorted((set(val_clips) | set(test_clips)) - set(clips))
    if unknown or set(val_clips) & set(test_clips):
        raise ValueError(
            f"val_clips={list(val_clips)}, test_clips={list(test_clips)}: each must name distinct clips "
            f"among {sorted(clips)} (unknown: {unknown})"
        )
    joints: dict[str, np.ndarray] = {}
    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for name, clip in clips.items():
        split = "val" if name in val_clips else "test" if name in test_clips else "train"
        motions = clip_motions(clip, **cut)
        if mirror:
            motions.update({f"M{n}": mirror_joints(j) for n, j in list(motions.items())})
        joints.update(motions)
        splits[split].extend(motions)
    return MotionSet(joints, splits, fps=FPS)


def build_demo_dataset(
    data_dir: str | Path,
    tile_seconds: float = 20.0,
    min_frames: int = 40,
    max_frames: int = 196,
    mirror: bool = True,
    val_clips: Sequence[str] = DEFAULT_VAL_CLIPS,
    test_clips: Sequence[str] = DEFAULT_TEST_CLIPS,
    seed: int = 0,
    min_turn_degrees: float = MIN_TURN_DEGREES,
    motions_dir: str | Path | None = None,
) -> Path:
    """Write (or find cached) the DeepMimic demo dataset in the HumanML3D layout; see the module
    docstring and `datamodules.cache`. motions_dir: where the clips are (default: pybullet's);
    not a parameter of the cache, whose key is the clips' fingerprint."""
    if not 2 <= min_frames <= max_frames:
        raise ValueError(f"need 2 <= min_frames <= max_frames, got {min_frames}, {max_frames}")
    motions_dir = Path(motions_dir) if motions_dir is not None else deepmimic.default_motions_dir()
    paths = deepmimic.clip_paths(motions_dir)
    cut = dict(tile_seconds=tile_seconds, min_frames=min_frames, max_frames=max_frames, seed=seed,
               min_turn_degrees=min_turn_degrees)  # fmt: skip
    split = dict(mirror=mirror, val_clips=list(val_clips), test_clips=list(test_clips))

    def make() -> MotionSet:
        clips = {name: deepmimic.parse_clip(name, path.read_text()) for name, path in paths.items()}
        return make_demo_motions(clips, **split, **cut)

    return build_cached(
        data_dir,
        builder=BUILDER_NAME,
        version=BUILDER_VERSION,
        params={**cut, **split, "fps": FPS},
        source_fingerprint=source_fingerprint(list(paths.values()), motions_dir),
        make=make,
        code_files=[Path(__file__), Path(deepmimic.__file__)],
    )
