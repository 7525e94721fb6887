"""A user's motion capture (BVH files, joint arrays) as a HumanML3D-layout dataset: `motion-rvq-prepare`.

```python
from datamodules.prepare import PrepareOptions, prepare
result = prepare("mocap/", "data/mine", PrepareOptions())   # then data=humanml3d data.data_dir=data/mine
result.index["summary"]                                    # files, pieces, frames, seconds, skipped
```

Every .bvh, .npy and .npz under SRC (sorted, hidden files and OUT left out) is read as SMPL-22
joints in metres, Y up, at `fps` (`datamodules.mocap`), cut into pieces, split by file and
written through `datamodules.cache` (features, joints, split files, Mean/Std of the train
split, the manifest), with OUT/index.json: per file its path, frame rate, frames, duration,
units, up axis, joint map, pieces and split, and the files skipped with the reason.

- Lengths count the dataset's motion frames (rows of new_joint_vecs, as data.max_length and
  data.min_length do): a motion of L frames is made of L + 1 joint frames (features are
  velocities between frames). A file longer than `max_length` is cut into pieces of at most
  `max_length` frames, consecutive pieces sharing `overlap` frames; pieces and files shorter
  than `min_length` are skipped and counted. Names: the path relative to SRC without its
  suffix, "/" replaced by "_", plus `_NNN` per piece when a file is cut.
- Splits are by file (all pieces of a file in one split): each file's place in a seeded order
  (sha256 of the seed and its path) decides, train taking the first `split[0]` share, then val,
  then test (each split with a share gets at least one file when there are enough); or the
  user's lists: `split_dir`/train.txt, val.txt, test.txt, one file a line, by name, relative
  path, or relative path without suffix.
- Caching: the manifest's key is the options and a fingerprint of every source file (and of
  the split lists and a YAML joint map); a rerun with the same files and options returns at
  once, anything else rebuilds. All files are read before anything is written, so a bad file
  with `on_bad_file="error"` leaves OUT untouched; the build writes a staging directory and
  swaps it in, so an interrupted prepare leaves no partial dataset and is redone when rerun.
- `skeleton="kit21"`: KIT-ML-style output (21 joints, 251 dims, millimetres;
  `datamodules.joint_maps.kit21_from_smpl22`), 12.5 fps unless `fps` is given.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from datamodules import bvh as bvh_module
from datamodules import joint_maps, mocap
from datamodules.cache import (
    MANIFEST,
    SPLITS,
    MotionSet,
    build_cached,
    expected_manifest,
    fingerprint_files,
    is_complete,
    read_manifest,
)
from datamodules.mocap import ReadOptions, read_source
from datamodules.names import name_problem
from datamodules.npy import MotionDataError
from datamodules.prepare_splits import (
    PrepareError,
    assign_splits,
    check_split_lists,
    read_split_dir,
    source_name,
)

BUILDER_NAME = "prepare"
BUILDER_VERSION = 1
INDEX = "index.json"
DEFAULT_FPS = {"smpl22": 20.0, "kit21": 12.5}
KIT_MM = 1000.0  # KIT-ML positions are millimetres


@dataclass(frozen=True)
class PrepareOptions:
    """The options of `motion-rvq-prepare` (see its --help). fps None: 20, or 12.5 for kit21."""

    fps: float | None = None
    max_length: int = 196
    min_length: int = 40
    overlap: int = 0
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    split_dir: str | None = None
    seed: int = 0
    skeleton: str = "smpl22"
    joint_map: str = "auto"
    joint_names: tuple[str, ...] | None = None
    source_fps: float | None = None
    units: str = "auto"
    up: str = "auto"
    on_bad_file: str = "error"

    @property
    def output_fps(self) -> float:
        return float(self.fps) if self.fps is not None else DEFAULT_FPS[self.skeleton]

    def check(self) -> None:
        """PrepareError naming the first bad option."""
        checks = [
            (self.skeleton in DEFAULT_FPS, f"--skeleton {self.skeleton}: expected smpl22 or kit21"),
            (self.fps is None or 0 < self.fps < math.inf, f"--fps {self.fps}: expected a number > 0"),
            (self.source_fps is None or 0 < self.source_fps < math.inf,
             f"--source-fps {self.source_fps}: expected a number > 0"),
            (2 <= self.min_length <= self.max_length,
             f"--min-length {self.min_length}, --max-length {self.max_length}: expected 2 <= min <= max"),
            (0 <= self.overlap < self.max_length,
             f"--overlap {self.overlap}: expected 0 <= overlap < --max-length {self.max_length}"),
            (len(self.split) == 3 and all(s >= 0 for s in self.split) and self.split[0] > 0,
             f"--split {','.join(map(str, self.split))}: expected three shares train,val,test >= 0, train > 0"),
            (self.units in ("auto", *mocap.UNITS), f"--units {self.units}: expected auto, {', '.join(mocap.UNITS)}"),
            (self.up in ("auto", "y", "z"), f"--up {self.up}: expected auto, y or z"),
            (self.on_bad_file in ("error", "skip"), f"--on-bad-file {self.on_bad_file}: expected error or skip"),
        ]  # fmt: skip
        for ok, message in checks:
            if not ok:
                raise PrepareError(message)


@dataclass
class PrepareResult:
    """What `prepare` did: the dataset directory, its index, whether it was already complete,
    and the seconds it took."""

    out: Path
    index: dict[str, Any]
    cached: bool
    seconds: float


Progress = Callable[[int, int, str], None]  # (files done, files in all, the file being read)


def prepare(
    src: str | os.PathLike, out: str | os.PathLike, options: PrepareOptions, progress: Progress | None = None
) -> PrepareResult:
    """Prepare every motion file under `src` into `out` (see the module docstring)."""
    started = time.perf_counter()
    options.check()
    src, out = Path(src).expanduser().absolute(), Path(out).expanduser().absolute()
    if not src.is_dir():
        raise PrepareError(f"SRC {src}: expected a directory of .bvh/.npy/.npz files")
    if out == src or src.is_relative_to(out):
        raise PrepareError(f"OUT {out} holds SRC {src}: expected an output directory outside the sources")
    joint_map = joint_maps.load_joint_map(options.joint_map)
    built = [m.parent for m in src.rglob(MANIFEST)]  # datasets prepared into SRC before: not sources
    sources = mocap.find_sources(src, exclude=[out, *built])
    if not sources:
        raise PrepareError(f"SRC {src}: no .bvh, .npy or .npz files under it")
    sources, unusable = usable_sources(src, sources, options.on_bad_file)
    user_splits = read_split_dir(Path(options.split_dir)) if options.split_dir else None
    if user_splits is not None:
        check_split_lists(
            user_splits, [p.relative_to(src).as_posix() for p in sources], options.split_dir, src
        )
    params = _params(options, joint_map)
    fingerprint = _source_fingerprint(sources, src, options, user_splits)
    code_files = [Path(__file__), Path(mocap.__file__), Path(joint_maps.__file__), Path(bvh_module.__file__)]
    expected = expected_manifest(BUILDER_NAME, BUILDER_VERSION, params, fingerprint, code_files)
    if is_complete(out, expected):
        return PrepareResult(out, json.loads((out / INDEX).read_text()), True, time.perf_counter() - started)
    if out.is_dir() and read_manifest(out) is None and any(out.iterdir()):
        raise PrepareError(
            f"OUT {out} exists, is not empty and has no {MANIFEST}: it was not written by a dataset builder, "
            "so it is left alone; expected a new or empty directory"
        )
    motions, index = read_all(src, sources, options, joint_map, user_splits, progress, skipped=unusable)
    if progress is not None:
        progress(len(sources), len(sources), f"writing {len(motions.joints)} motions")
    build_cached(
        out,
        builder=BUILDER_NAME,
        version=BUILDER_VERSION,
        params=params,
        source_fingerprint=fingerprint,
        make=lambda: motions,
        code_files=code_files,
    )
    return PrepareResult(out, index, False, time.perf_counter() - started)


def read_all(
    src: Path,
    sources: Sequence[Path],
    options: PrepareOptions,
    joint_map: joint_maps.JointMap | None,
    user_splits: dict[str, tuple[str, Path, int]] | None,
    progress: Progress | None = None,
    skipped: Sequence[dict[str, str]] = (),
) -> tuple[MotionSet, dict[str, Any]]:
    """Read, cut and split every source: the MotionSet to write and its index (`skipped`: the
    files left out before, by `usable_sources`)."""
    fps = options.output_fps
    read = ReadOptions(fps, joint_map, options.units, options.up, options.source_fps, options.joint_names)
    files, skipped, pieces, owners = [], list(skipped), {}, {}
    maps: dict[str, dict] = {}
    for done, path in enumerate(sources):
        rel = path.relative_to(src).as_posix()
        if progress is not None:
            progress(done, len(sources), rel)
        try:
            motion = read_source(path, read, label=os.fspath(path))
            cut = cut_pieces(len(motion.joints), options.max_length, options.min_length, options.overlap)
            if not cut.kept:
                raise _TooShort(
                    f"{len(motion.joints) - 1} frames at {fps:g} fps, fewer than --min-length {options.min_length}"
                )
            stem = source_name(rel)
            names = [f"{stem}_{k:03d}" for k in range(len(cut.kept))] if cut.was_cut else [stem]
            for name in names:
                if name_problem(name) is not None or _name_trouble(name) is not None or name in owners:
                    other = f" (that of {owners[name]})" if name in owners else ""
                    raise mocap.BadSourceFile(f"{path}: its motion name {name!r} is not a usable name{other}")
        except _TooShort as short:
            skipped.append({"path": rel, "reason": str(short)})
            continue
        except (MotionDataError, OSError) as error:
            if isinstance(error, OSError):
                error = mocap.BadSourceFile(f"{path}: cannot be read ({error.strerror or error})")
            if options.on_bad_file == "error":
                error.bad_source = rel  # type: ignore[union-attr]  # the command's hint
                raise error from None
            skipped.append({"path": rel, "reason": _reason(str(error), os.fspath(path))})
            continue
        joints = (
            motion.joints
            if options.skeleton == "smpl22"
            else joint_maps.kit21_from_smpl22(motion.joints) * KIT_MM
        )
        entries = []
        for name, (start, stop) in zip(names, cut.kept, strict=True):
            owners[name] = rel
            pieces[name] = joints[start:stop]
            entries.append({"name": name, "start": start, "stop": stop, "frames": stop - start - 1})
        map_key = _map_key(maps, motion.joint_map.to_json())
        info = {"path": rel, **motion.info, "joint_map": map_key, "pieces": entries}
        if cut.dropped:
            info["dropped_tail_frames"] = cut.dropped
        files.append(info)
    if progress is not None:
        progress(len(sources), len(sources), "")
    if not files:
        reasons = "; ".join(f"{s['path']}: {s['reason']}" for s in skipped[:3])
        raise PrepareError(f"none of the {len(sources)} files under {src} could be prepared ({reasons})")
    assign = assign_splits([f["path"] for f in files], options, user_splits)
    splits: dict[str, list[str]] = {s: [] for s in SPLITS}
    for info in files:
        info["split"] = assign[info["path"]]
        splits[info["split"]] += [p["name"] for p in info["pieces"]]
    if not splits["train"]:
        raise PrepareError(
            "the train split is empty: expected at least one prepared file in train (Mean/Std)"
        )
    index = _index(options, fps, sources, files, skipped, maps, splits)
    motions = MotionSet(pieces, splits, fps=fps, skeleton=options.skeleton, extra_files={INDEX: index})
    return motions, index


def _reason(message: str, path: str) -> str:
    """A bad file's one-line message without its path: "line 12: ..." for a line of a BVH file."""
    message = " ".join(message.split())
    if message.startswith(f"{path}:"):
        message = message[len(path) + 1 :].lstrip()
        number, colon, rest = message.partition(":")
        if colon and number.isdigit():
            message = f"line {number}:{rest}"
    return message


class _TooShort(Exception):
    """A file too short for one motion: skipped, whatever `on_bad_file` says."""


@dataclass(frozen=True)
class Pieces:
    """[start, stop) joint frames of the pieces kept; whether the file was cut; frames dropped."""

    kept: list[tuple[int, int]]
    was_cut: bool
    dropped: int


def cut_pieces(num_frames: int, max_length: int, min_length: int, overlap: int) -> Pieces:
    """Pieces of at most `max_length` motion frames (max_length + 1 joint frames), consecutive
    pieces sharing `overlap` motion frames; a last piece under `min_length` is dropped."""
    if num_frames - 1 <= max_length:
        kept = [(0, num_frames)] if num_frames - 1 >= min_length else []
        return Pieces(kept, False, 0 if kept else num_frames - 1)
    bounds, start = [], 0
    while True:
        stop = min(start + max_length + 1, num_frames)
        bounds.append((start, stop))
        if stop >= num_frames:
            break
        start += max_length - overlap
    kept = [(a, b) for a, b in bounds if b - a - 1 >= min_length]
    dropped = sum(b - a - 1 for a, b in bounds if b - a - 1 < min_length)
    return Pieces(kept, True, dropped)


def _name_trouble(name: str) -> str | None:
    """Why `name` would not survive a split file (read back line by line, stripped), or None."""
    if name != name.strip():
        return "it begins or ends with white space"
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        return "it holds a control character"
    return None


def usable_sources(
    src: Path, sources: Sequence[Path], on_bad_file: str
) -> tuple[list[Path], list[dict[str, str]]]:
    """The sources that can be read and named: regular files (not a dangling link or a pipe,
    which would be opened before any reading), under UTF-8 names. The others are an error
    naming the first, or with on_bad_file="skip" left out ({"path", "reason"} each)."""
    usable, left_out = [], []
    for path in sources:
        rel = path.relative_to(src).as_posix()
        try:
            rel.encode()
            reason = None if path.is_file() else "not a regular file (a dangling link, a pipe?)"
        except UnicodeEncodeError:
            reason = "its name is not valid UTF-8"
            rel = os.fsencode(rel).decode(errors="backslashreplace")  # the bytes, shown
        if reason is None:
            usable.append(path)
        elif on_bad_file == "error":
            error = PrepareError(f"{src / rel}: {reason}")
            error.bad_source = rel  # type: ignore[attr-defined]  # the command's hint
            raise error
        else:
            left_out.append({"path": rel, "reason": reason})
    return usable, left_out


def _map_key(maps: dict[str, dict], resolved: dict) -> str:
    """The index's name for a resolved joint map: its map's name, numbered when rigs differ."""
    base = os.path.basename(resolved["map"])
    for key, known in maps.items():
        if known == resolved:
            return key
    key = base if base not in maps else f"{base}-{sum(k.startswith(base) for k in maps) + 1}"
    maps[key] = resolved
    return key


def _params(options: PrepareOptions, joint_map: joint_maps.JointMap | None) -> dict[str, Any]:
    params = asdict(options)
    params["fps"] = options.output_fps
    params["joint_map"] = joint_maps.map_to_json(joint_map)
    params["split_dir"] = options.split_dir is not None  # the lists themselves are fingerprinted
    return json.loads(json.dumps(params))


def _source_fingerprint(
    sources: Sequence[Path], src: Path, options: PrepareOptions, user_splits: dict | None
) -> str:
    digest = hashlib.sha256(fingerprint_files(list(sources), root=src).encode())
    if user_splits is not None:
        digest.update(json.dumps({k: v[0] for k, v in sorted(user_splits.items())}).encode())
    return "sha256:" + digest.hexdigest()


def _index(
    options: PrepareOptions,
    fps: float,
    sources: Sequence[Path],
    files: list[dict],
    skipped: list[dict],
    maps: dict[str, dict],
    splits: dict[str, list[str]],
) -> dict[str, Any]:
    frames = sum(p["frames"] for f in files for p in f["pieces"])
    summary = {
        "files": len(files) + len(skipped),  # every file found is one or the other
        "prepared": len(files),
        "skipped": len(skipped),
        "source_frames": sum(f["frames"] for f in files),
        "source_seconds": round(sum(f["duration"] for f in files), 3),
        "pieces": sum(len(f["pieces"]) for f in files),
        "frames": frames,
        "seconds": round(frames / fps, 3),
        "dropped_tail_frames": sum(f.get("dropped_tail_frames", 0) for f in files),
        "splits": {
            s: {"files": sum(f["split"] == s for f in files), "pieces": len(splits[s])} for s in SPLITS
        },
    }
    return {
        "builder": BUILDER_NAME,
        "version": BUILDER_VERSION,
        "fps": fps,
        "skeleton": options.skeleton,
        "options": {**asdict(options), "fps": fps},
        "joint_maps": maps,
        "files": files,
        "skipped": skipped,
        "summary": summary,
    }
