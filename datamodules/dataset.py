"""Motions of a HumanML3D-layout directory: checked reading, feature storage, the Dataset.

    DATA_DIR/new_joint_vecs/<name>.npy   (T, D) float features
    DATA_DIR/<split>.txt                 one <name> per line
    DATA_DIR/Mean.npy, Std.npy           (D,) float32 normalisation statistics

Files are read with `allow_pickle=False` and checked in the main process (header, shape, dim,
dtype, NaN/Inf), so a bad file is reported by name before any worker process starts.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

MOTION_DIR = "new_joint_vecs"
MEAN_FILE, STD_FILE = "Mean.npy", "Std.npy"


class MotionDataError(ValueError):
    """Bad data on disk or a bad data setting; the message says what, where, and what was expected."""


class BadMotionFile(Exception):
    """One motion file that cannot be used; `str(e)` is the reason."""


@dataclass(frozen=True)
class MotionFile:
    """A motion file whose header was read: `length` T frames of `dim` features."""

    name: str
    path: Path
    length: int
    dim: int


@dataclass
class SplitScan:
    """The headers of a split's files: usable `files`, and `problems` as (path, reason)."""

    split: str
    listed: int
    files: list[MotionFile] = field(default_factory=list)
    problems: list[tuple[Path, str]] = field(default_factory=list)


def motion_path(data_dir: Path, name: str) -> Path:
    return data_dir / MOTION_DIR / f"{name}.npy"


def read_split(data_dir: Path, split: str) -> list[str]:
    """The motion names listed in DATA_DIR/<split>.txt (blank lines ignored, a trailing .npy tolerated)."""
    path = data_dir / f"{split}.txt"
    if not path.is_file():
        raise MotionDataError(
            f"split file {path} not found: expected one motion name per line "
            f"(HumanML3D layout: DATA_DIR/train.txt, val.txt, test.txt)"
        )
    names = [line.strip().removesuffix(".npy") for line in path.read_text().splitlines()]
    names = [name for name in names if name]
    if not names:
        raise MotionDataError(f"split file {path} lists no motions: expected one motion name per line")
    return names


def read_npy_header(path: Path) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype from a .npy header, without reading the data. BadMotionFile if it is not a .npy."""
    fmt = np.lib.format
    try:
        with open(path, "rb") as f:
            version = fmt.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = fmt.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _, dtype = fmt.read_array_header_2_0(f)
            else:
                arr = np.load(path, mmap_mode="r", allow_pickle=False)
                shape, dtype = arr.shape, arr.dtype
    except (ValueError, OSError, EOFError, SyntaxError) as e:
        raise BadMotionFile(f"not a valid .npy file ({e})") from e
    return tuple(int(n) for n in shape), np.dtype(dtype)


def header_problem(shape: tuple[int, ...], dtype: np.dtype) -> str | None:
    """Why a (shape, dtype) cannot be a motion, or None. The feature dim is checked by the caller."""
    if dtype.hasobject:
        return "holds Python objects (it needs pickle to load); save motions as plain float32 arrays"
    if dtype.kind != "f":
        return f"has dtype {dtype}, expected a float array (float32)"
    if len(shape) != 2:
        return f"has shape {shape}, expected (T, D): T frames of D features"
    if shape[0] == 0:
        return "has 0 frames, expected at least 1"
    return None


def scan_split(data_dir: Path, split: str) -> SplitScan:
    """Read the split file and every listed file's header (the data itself is read later)."""
    names = read_split(data_dir, split)
    scan = SplitScan(split, listed=len(names))
    for name in names:
        path = motion_path(data_dir, name)
        if not path.is_file():
            scan.problems.append(
                (path, f"missing: '{name}' is listed in {split}.txt but {path.name} does not exist")
            )
            continue
        try:
            shape, dtype = read_npy_header(path)
        except BadMotionFile as e:
            scan.problems.append((path, str(e)))
            continue
        problem = header_problem(shape, dtype)
        if problem is not None:
            scan.problems.append((path, problem))
            continue
        scan.files.append(MotionFile(name, path, shape[0], shape[1]))
    return scan


def common_dim(files: Sequence[MotionFile]) -> int | None:
    """The feature dim most files have (the first one's on a tie); None for no files."""
    ranked = Counter(f.dim for f in files).most_common(1)  # ties keep first-seen order
    return ranked[0][0] if ranked else None


def read_motion(path: Path, mmap: bool = False) -> np.ndarray:
    """The (T, D) array of a motion file, never unpickling; memory-mapped (read-only) if `mmap`."""
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise BadMotionFile(f"not a valid .npy file ({e})") from e


def read_stats_file(path: Path, dim: int | None, positive: bool = False) -> np.ndarray:
    """A (D,) float32 statistics file (Mean.npy / Std.npy), checked: MotionDataError naming it if bad."""
    try:
        _, dtype = read_npy_header(path)
        if dtype.hasobject or dtype.kind != "f":
            raise BadMotionFile(f"has dtype {dtype}, expected float32")
        stats = np.asarray(np.load(path, allow_pickle=False), dtype=np.float32)
    except BadMotionFile as e:
        raise MotionDataError(
            f"{path} {e}: delete it to recompute the statistics from the train split"
        ) from e
    if stats.ndim != 1 or (dim is not None and stats.shape[0] != dim):
        want = f"({dim},)" if dim is not None else "(D,)"
        raise MotionDataError(
            f"{path} has shape {stats.shape}, expected {want} to match the feature dim of the motions "
            f"(feature_dim / new_joint_vecs): are these another dataset's statistics? Delete {path.name} "
            f"to recompute it from the train split"
        )
    problem = finite_problem(stats[None])
    if problem is not None:
        raise MotionDataError(f"{path} {problem}")
    if positive and (stats <= 0).any():
        raise MotionDataError(
            f"{path} has entries <= 0 at dims {np.flatnonzero(stats <= 0)[:10].tolist()}: a std must be > 0"
        )
    return stats


def finite_problem(x: np.ndarray) -> str | None:
    bad = ~np.isfinite(x)
    if not bad.any():
        return None
    t, d = np.argwhere(bad)[0]
    return f"contains NaN or Inf ({int(bad.sum())} values, first at frame {t}, dim {d}): expected finite features"


class InMemoryFeatures:
    """Every motion in one (F, D) float32 tensor, motion i at rows offsets[i]:offsets[i + 1].

    Filled raw, then normalised in place once with `normalise_`. A torch tensor (not a NumPy
    array) so that spawned worker processes receive it through shared memory, not as a copy.
    """

    def __init__(self, features: Tensor, offsets: np.ndarray) -> None:
        self.features, self.offsets, self.normalised = features, offsets, False

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def frames(self, i: int, start: int, stop: int) -> Tensor:
        """(stop - start, D) frames of motion i (a view)."""
        base = int(self.offsets[i])
        return self.features[base + start : base + stop]

    def raw_motions(self) -> Iterator[np.ndarray]:
        if self.normalised:
            raise RuntimeError("the features are already normalised")
        view = self.features.numpy()
        for i in range(len(self)):
            yield view[self.offsets[i] : self.offsets[i + 1]]

    def normalise_(self, mean: np.ndarray, std: np.ndarray) -> None:
        """x <- (x - mean) / std in float32, motion by motion (as MemmapFeatures does per item)."""
        for x in self.raw_motions():
            np.subtract(x, mean, out=x)
            np.divide(x, std, out=x)
        self.normalised = True


class MemmapFeatures:
    """Motions read on demand from their memory-mapped files and normalised per item.

    Holds only paths, so it pickles cheaply into worker processes; for data larger than memory.
    """

    def __init__(self, paths: Sequence[Path]) -> None:
        self.paths = [str(p) for p in paths]
        self.mean: np.ndarray | None = None
        self.std: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.paths)

    def _raw(self, i: int, start: int = 0, stop: int | None = None) -> np.ndarray:
        return np.asarray(
            np.load(self.paths[i], mmap_mode="r", allow_pickle=False)[start:stop], dtype=np.float32
        )

    def frames(self, i: int, start: int, stop: int) -> Tensor:
        if self.mean is None or self.std is None:
            raise RuntimeError("normalise_(mean, std) first")
        return torch.from_numpy((self._raw(i, start, stop) - self.mean) / self.std)

    def raw_motions(self) -> Iterator[np.ndarray]:
        for i in range(len(self)):
            yield self._raw(i)

    def normalise_(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.mean, self.std = mean, std


Features = InMemoryFeatures | MemmapFeatures


def read_features(
    files: Sequence[MotionFile], mmap: bool
) -> tuple[Features, list[MotionFile], list[tuple[Path, str]]]:
    """Read and check every file's data: (features of the good files, the good files, problems).

    In memory: one buffer sized from the headers, filled file by file (no second copy).
    With `mmap`: each file is mapped and checked, and only its path kept.
    """
    good: list[MotionFile] = []
    problems: list[tuple[Path, str]] = []
    if mmap:
        for f in files:
            try:
                problem = finite_problem(read_motion(f.path, mmap=True))
            except BadMotionFile as e:
                problem = str(e)
            if problem is None:
                good.append(f)
            else:
                problems.append((f.path, problem))
        return MemmapFeatures([f.path for f in good]), good, problems
    dim = files[0].dim if files else 0
    buffer = torch.empty(sum(f.length for f in files), dim, dtype=torch.float32)
    view, offsets, pos = buffer.numpy(), [0], 0
    for f in files:
        try:
            view[pos : pos + f.length] = read_motion(f.path, mmap=True)
            problem = finite_problem(view[pos : pos + f.length])
        except BadMotionFile as e:
            problem = str(e)
        if problem is not None:
            problems.append((f.path, problem))
            continue
        pos += f.length
        offsets.append(pos)
        good.append(f)
    features = buffer[:pos] if pos == len(buffer) else buffer[:pos].clone()
    return InMemoryFeatures(features, np.asarray(offsets, dtype=np.int64)), good, problems


_MASK64 = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


def crop_start(seed: int, epoch: int, index: int, span: int) -> int:
    """A start in [0, span), a pure function of (seed, epoch, index): no global RNG, any worker."""
    return _splitmix64(_splitmix64(_splitmix64(seed & _MASK64) ^ epoch) ^ index) % span


class MotionDataset(Dataset):
    """The motions of one split, normalised, cropped to at most `crop_length` frames.

    Item `key` is an index or an (index, epoch) pair (what LengthBucketBatchSampler yields). A motion
    longer than `crop_length` gives a crop starting at `crop_start(seed, epoch, index, ...)` when
    `random_crop`, else its first `crop_length` frames. A shorter one is returned whole.

    Returns {"motion": (L, D) float32 tensor, "length": L, "name": str}, L = min(T, crop_length).
    With in-memory features the motion is a view of the shared store: copy it before changing it.
    """

    def __init__(
        self,
        features: Features,
        names: Sequence[str],
        lengths: Sequence[int] | np.ndarray,
        rows: Sequence[int] | np.ndarray | None = None,
        *,
        crop_length: int,
        random_crop: bool = False,
        seed: int = 0,
    ) -> None:
        self.features = features
        self.names = list(names)
        self.lengths = np.asarray(lengths, dtype=np.int64)  # (n,) frames in the file
        self.rows = np.arange(len(self.names)) if rows is None else np.asarray(rows, dtype=np.int64)
        self.crop_length, self.random_crop, self.seed = int(crop_length), bool(random_crop), int(seed)
        self.item_lengths = np.minimum(self.lengths, self.crop_length)  # (n,) frames of each item

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        index, epoch = (int(key[0]), int(key[1])) if isinstance(key, tuple) else (int(key), 0)
        total, length = int(self.lengths[index]), int(self.item_lengths[index])
        start = (
            crop_start(self.seed, epoch, index, total - length + 1)
            if self.random_crop and total > length
            else 0
        )
        motion = self.features.frames(int(self.rows[index]), start, start + length)
        return {"motion": motion, "length": length, "name": self.names[index]}


def format_problems(problems: Sequence[tuple[Path, str]], root: Path, limit: int = 50) -> str:
    """One line per problem, paths relative to `root`."""
    lines = [f"  {os.path.relpath(path, root)}: {reason}" for path, reason in problems[:limit]]
    if len(problems) > limit:
        lines.append(f"  ... and {len(problems) - limit} more")
    return "\n".join(lines)
