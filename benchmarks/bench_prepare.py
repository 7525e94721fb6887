"""Speed of bringing BVH motion capture in (motion-rvq-prepare): parsing, FK, features, end to end.

1 hour (or --minutes) of 120 fps motion on a generated 22-joint rig (the SMPL-22 joints with
SMPL-like offsets in centimetres, smooth random rotations: a sum of slow sinusoids per joint and
axis, the root walking a smooth path) is written as BVH files of --file-minutes each to a
temporary directory. Then, each the best of --repeats runs after a warm-up:

  parse  read_bvh on every file (reading the text included), in frames/s
  fk     forward_kinematics on every parsed file (global positions and rotations), in frames/s
  read_source   what motion-rvq-prepare does per file: parse, FK, joint map, units, up axis,
                resampling to 20 fps (frames/s of the 120 fps input)
  features      joints_to_features of the 20 fps pieces (frames/s of the 120 fps input)
  prepare       motion-rvq-prepare end to end into a new directory (files written and fsync'd)

With the `bvhio` package (MIT; `pip install bvhio`) installed: its read (readAsHierarchy) and its
forward kinematics (loadPose and every joint's PositionWorld, frame by frame) on the first
--bvhio-seconds of the first file (it is about 200x slower), in frames/s, and the largest
difference of its positions from ours. Skipped with a note when it is not installed.

    python benchmarks/bench_prepare.py [--minutes 60] [--file-minutes 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np
from machine import cpu_model  # benchmarks/machine.py: run as python benchmarks/<name>.py

from datamodules.bvh import BVH, forward_kinematics, read_bvh, write_bvh
from datamodules.mocap import ReadOptions, read_source
from datamodules.prepare import PrepareOptions, cut_pieces, prepare
from datamodules.synthetic import REST_OFFSETS
from motion_rvq.features import SMPL22_SKELETON, joints_to_features

FPS = 120
CENTIMETRES = 100.0  # REST_OFFSETS are metres; most BVH files are in centimetres
ORDERS = ["ZYX"] + ["ZXY"] * (
    SMPL22_SKELETON.num_joints - 1
)  # root as CMU and LAFAN1 write it, joints as Mixamo


def smooth_motion(rng: np.random.Generator, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """(frames, 22, 3) Euler angles in degrees and (frames, 3) root positions in centimetres."""
    joints = SMPL22_SKELETON.num_joints
    t = np.arange(frames) / FPS
    angles = np.zeros((frames, joints, 3))
    for _ in range(3):  # three sinusoids per joint and axis, 0.1-1.5 Hz, up to 25 degrees each
        freq = rng.uniform(0.1, 1.5, (joints, 3))
        phase = rng.uniform(0, 2 * np.pi, (joints, 3))
        amp = rng.uniform(2.0, 25.0, (joints, 3))
        angles += amp * np.sin(2 * np.pi * freq * t[:, None, None] + phase)
    heading = np.cumsum(rng.normal(0.0, 0.4, frames)) / FPS  # a slow random turn, radians
    angles[:, 0, 1] = (np.degrees(heading) + 180.0) % 360.0 - 180.0  # the root's yaw: its Yrotation (ZYX)
    speed = 80.0 + 40.0 * np.sin(2 * np.pi * 0.05 * t)  # cm/s
    root = np.stack(
        [np.cumsum(speed * np.sin(heading)) / FPS, 90.0 + 3.0 * np.sin(2 * np.pi * 1.8 * t),
         np.cumsum(speed * np.cos(heading)) / FPS],
        axis=1,
    )  # fmt: skip
    return angles, root


def write_hour(directory: Path, minutes: float, file_minutes: float, seed: int = 0) -> list[Path]:
    """`minutes` of 120 fps motion as BVH files of at most `file_minutes` each, in `directory`."""
    rng = np.random.default_rng(seed)
    total, per_file = round(minutes * 60 * FPS), max(1, round(file_minutes * 60 * FPS))
    paths = []
    for i, start in enumerate(range(0, total, per_file)):
        angles, root = smooth_motion(rng, min(per_file, total - start))
        path = directory / f"take_{i:03d}.bvh"
        offsets = REST_OFFSETS * CENTIMETRES
        write_bvh(path, SMPL22_SKELETON.joint_names, SMPL22_SKELETON.parents, offsets, angles, ORDERS, root, FPS,
                  precision=6)  # fmt: skip
        paths.append(path)
    return paths


def best_of(repeats: int, run) -> tuple[float, object]:
    """The shortest of `repeats` timed calls of run() after one untimed warm-up, and its result."""
    result = run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = run()
        times.append(time.perf_counter() - start)
    return min(times), result


def parse_fk_figures(paths: list[Path], repeats: int) -> tuple[dict, list[BVH]]:
    parse_s, parsed = best_of(repeats, lambda: [read_bvh(p) for p in paths])
    frames = sum(len(b.motion) for b in parsed)
    fk_s, _ = best_of(repeats, lambda: [forward_kinematics(b) for b in parsed])
    size = sum(p.stat().st_size for p in paths)
    figures = {
        "files": len(paths),
        "frames": frames,
        "motion_seconds": frames / FPS,
        "megabytes": size / 1e6,
        "parse": {"seconds": parse_s, "frames_per_s": frames / parse_s, "mb_per_s": size / 1e6 / parse_s},
        "fk": {"seconds": fk_s, "frames_per_s": frames / fk_s},
    }
    return figures, parsed


def bvhio_figures(path: Path, seconds: float, repeats: int, directory: Path) -> dict:
    """bvhio's read and forward kinematics on the first `seconds` of `path`, against ours."""
    try:
        import bvhio
    except ImportError:
        return {"skipped": "bvhio is not installed (pip install bvhio)"}
    ours = read_bvh(path)
    frames = len(ours.motion) if seconds <= 0 else min(len(ours.motion), max(1, round(seconds * FPS)))
    head = path
    if frames < len(ours.motion):  # the file's first `frames` frames
        head, text = directory / "bvhio_head.bvh", path.read_text().split("\n")
        motion_at = text.index("MOTION")
        text[motion_at + 1] = f"Frames: {frames}"
        head.write_text("\n".join(text[: motion_at + 3 + frames]) + "\n")
    read_s, root = best_of(repeats, lambda: bvhio.readAsHierarchy(str(head)))
    joints = [joint for joint, _, _ in root.layout()]

    def world_positions() -> np.ndarray:
        positions = np.empty((frames, len(joints), 3))
        for frame in range(frames):
            root.loadPose(frame)
            for k, joint in enumerate(joints):
                positions[frame, k] = tuple(joint.PositionWorld)
        return positions

    fk_s, theirs = best_of(repeats, world_positions)
    mine = forward_kinematics(read_bvh(head))[0]
    same_names = [j.Name for j in joints] == ours.names
    return {
        "version": version("bvhio"),
        "frames": frames,
        "read": {"seconds": read_s, "frames_per_s": frames / read_s},
        "fk": {"seconds": fk_s, "frames_per_s": frames / fk_s},
        "same_joint_order": same_names,
        "max_position_difference_cm": float(np.abs(theirs - mine).max()) if same_names else None,
    }


def prepare_figures(paths: list[Path], repeats: int) -> dict:
    """The rest of motion-rvq-prepare on the same files: reading as the command does (parse, FK,
    joint map, units, up axis, resampling to 20 fps: `read_source`), the features of the
    pieces (`joints_to_features`, motions of one length batched as `datamodules.cache` does),
    and the command end to end (`prepare()` into a new directory: files written, fsync'd)."""
    read_s, motions = best_of(repeats, lambda: [read_source(p, ReadOptions(fps=20.0)) for p in paths])
    frames = sum(m.info["frames"] for m in motions)
    groups: dict[int, list[np.ndarray]] = {}
    for m in motions:
        for a, b in cut_pieces(len(m.joints), 196, 40, 0).kept:
            groups.setdefault(b - a, []).append(m.joints[a:b])
    features_s, _ = best_of(repeats, lambda: [joints_to_features(np.stack(g)) for g in groups.values()])
    out = paths[0].parent / "prepared"  # inside SRC: find_sources leaves OUT out

    def end_to_end() -> None:
        shutil.rmtree(out, ignore_errors=True)
        prepare(paths[0].parent, out, PrepareOptions())

    whole_s, _ = best_of(repeats, end_to_end)
    row = lambda s: {"seconds": s, "frames_per_s": frames / s}  # noqa: E731
    return {"read_source": row(read_s), "features": row(features_s), "prepare": row(whole_s)}


def print_table(figures: dict) -> None:
    run = figures["data"]
    print(f"{run['files']} BVH files, {run['frames']} frames at {FPS} fps ({run['motion_seconds'] / 60:.1f} min of "
          f"motion, {run['megabytes']:.0f} MB), 22 joints; {figures['cpu']}")  # fmt: skip
    print(f"{'stage':<22}{'seconds':>10}{'frames/s':>14}{'x real time':>14}")
    rows = [("parse (read_bvh)", run["parse"]), ("fk (ours)", run["fk"])]
    rows += [(name, figures["prepare"][name]) for name in ("read_source", "features", "prepare")]
    bvhio = figures["bvhio"]
    if "skipped" not in bvhio:
        rows += [(f"bvhio read ({bvhio['frames']} fr)", bvhio["read"]), ("bvhio fk", bvhio["fk"])]
    for name, row in rows:
        print(
            f"{name:<22}{row['seconds']:>10.3f}{row['frames_per_s']:>14,.0f}{row['frames_per_s'] / FPS:>14,.1f}"
        )
    if "skipped" in bvhio:
        print(f"bvhio: {bvhio['skipped']}")
    else:
        print(f"bvhio {bvhio['version']}: positions differ from ours by at most "
              f"{bvhio['max_position_difference_cm']:.2e} cm (same joint order: {bvhio['same_joint_order']})")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--minutes", type=float, default=60.0, help="minutes of 120 fps motion (default 60)")
    parser.add_argument("--file-minutes", type=float, default=5.0, help="minutes per BVH file (default 5)")
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed runs after the warm-up; the best counts"
    )
    parser.add_argument(
        "--bvhio-seconds",
        type=float,
        default=30.0,
        help="seconds of motion bvhio reads (0: the whole first file)",
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_prepare_") as tmp:
        directory = Path(tmp)
        start = time.perf_counter()
        paths = write_hour(directory, args.minutes, args.file_minutes)
        written_s = time.perf_counter() - start
        data, _ = parse_fk_figures(paths, args.repeats)
        figures = {
            "cpu": cpu_model(),
            "fps": FPS,
            "joints": SMPL22_SKELETON.num_joints,
            "write_seconds": written_s,
            "data": data,
            "prepare": prepare_figures(paths, args.repeats),
            "bvhio": bvhio_figures(paths[0], args.bvhio_seconds, args.repeats, directory),
        }
    print_table(figures)
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
