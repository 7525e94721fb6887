"""Motions of a HumanML3D-layout directory: split files, feature storage, the Dataset.

    DATA_DIR/new_joint_vecs/<name>.npy   (T, D) float features
    DATA_DIR/<split>.txt                 one <name> per line
    DATA_DIR/Mean.npy, Std.npy           (D,) float32 normalisation statistics

Every file is checked in the main process (its header, shape, dim, dtype and NaN/Inf, by
`datamodules.npy`), so that a bad file is reported by name before any worker process starts.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from datamodules.names import list_file_text, name_problem
from datamodules.npy import BadMotionFile, MotionDataError, finite_problem, one_line, read_motion

MOTION_DIR = "new_joint_vecs"
MEAN_FILE, STD_FILE = "Mean.npy", "Std.npy"


@dataclass(frozen=True)
class MotionFile:
    """A motion file whose header was read: `length` T frames of `dim` features."""

    name: str
    path: Path
    length: int
    dim: int


def check_motion_name(name: str, where: str) -> str:
    """`name` if it is a plain file name, else a MotionDataError naming `where` it came from."""
    problem = name_problem(name)
    if problem is not None:
        raise MotionDataError(
            f"{where}: motion name {one_line(repr(name))} is not a plain file name ({problem}): expected a "
            f"name such as 000001 (the file {MOTION_DIR}/<name>.npy), never a path"
        )
    return name


def motion_path(data_dir: Path, name: str) -> Path:
    """DATA_DIR/new_joint_vecs/<name>.npy, for a plain file name only (MotionDataError otherwise)."""
    return data_dir / MOTION_DIR / f"{check_motion_name(name, 'motion_path')}.npy"


def read_split(data_dir: Path, split: str) -> list[str]:
    """The motion names listed in DATA_DIR/<split>.txt (blank lines ignored, a trailing .npy tolerated).

    Every name must be a plain file name (`name_problem`): a line such as `../../elsewhere/x` or
    `/abs/x` is a MotionDataError naming the split file, the line and the name, whatever
    `on_bad_file` says, since reading or writing it would leave the data directory.
    """
    path = data_dir / f"{split}.txt"
    if not path.is_file():
        raise MotionDataError(
            f"split file {path} not found: expected one motion name per line "
            f"(HumanML3D layout: DATA_DIR/train.txt, val.txt, test.txt)"
        )
    try:
        text = list_file_text(path)
    except ValueError as e:
        raise MotionDataError(f"split file {e}") from None
    names = []
    for number, line in enumerate(text.splitlines(), start=1):
        if line.strip():
            name = line.strip().removesuffix(".npy")
            names.append(check_motion_name(name, f"split file {path}, line {number}"))
    if not names:
        raise MotionDataError(f"split file {path} lists no motions: expected one motion name per line")
    return names


class InMemoryFeatures:
    """Every motion in one (F + 1, D) float32 tensor, motion i at rows offsets[i]:offsets[i + 1],
    then one row of zeros (row F = offsets[-1], `padding_row`), which resident batches gather
    for padded frames.

    Filled raw, then normalised in place once with `normalise_` (the zero row stays zero). A
    torch tensor (not a NumPy array) so that spawned worker processes receive it through shared
    memory, not as a copy. `features` may come without the zero row (F rows): it is then appended,
    at the cost of one copy.
    """

    def __init__(self, features: Tensor, offsets: np.ndarray) -> None:
        offsets = np.asarray(offsets, dtype=np.int64)
        if len(features) == offsets[-1]:
            features = torch.cat([features, features.new_zeros(1, features.shape[1])])
        if len(features) != offsets[-1] + 1 or bool(features[-1].any()):
            raise ValueError(
                f"features of {len(features)} rows for motions ending at row {offsets[-1]}: expected "
                f"{offsets[-1]} rows, or {offsets[-1] + 1} with the last all zero"
            )
        self.features, self.offsets, self.normalised = features, offsets, False

    @property
    def padding_row(self) -> int:
        """The row of zeros after the last motion."""
        return int(self.offsets[-1])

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
        """Frames start:stop of motion i as float32 (its header checked again, as read_motion does)."""
        x = read_motion(self.paths[i], mmap=True, check_finite=False)[start:stop]
        with np.errstate(over="ignore"):  # values beyond float32 were reported by read_features
            return np.asarray(x, dtype=np.float32)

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
                problem = _changed_problem(read_motion(f.path, mmap=True), f)
            except BadMotionFile as e:
                problem = e.reason
            if problem is None:
                good.append(f)
            else:
                problems.append((f.path, problem))
        return MemmapFeatures([f.path for f in good]), good, problems
    dim = files[0].dim if files else 0
    buffer = torch.empty(sum(f.length for f in files) + 1, dim, dtype=torch.float32)  # + the zero row
    view, offsets, pos = buffer.numpy(), [0], 0
    for f in files:
        try:
            x = read_motion(f.path, mmap=True, check_finite=False)
            problem = _changed_problem(x, f)
            if problem is None:
                with np.errstate(over="ignore"):  # beyond float32 becomes Inf: reported just below
                    view[pos : pos + f.length] = x
                problem = finite_problem(view[pos : pos + f.length])
        except BadMotionFile as e:
            problem = e.reason
        if problem is not None:
            problems.append((f.path, problem))
            continue
        pos += f.length
        offsets.append(pos)
        good.append(f)
    buffer[pos] = 0.0  # the padding row, after the last good motion
    features = buffer if pos + 1 == len(buffer) else buffer[: pos + 1].clone()
    return InMemoryFeatures(features, np.asarray(offsets, dtype=np.int64)), good, problems


def _changed_problem(x: np.ndarray, f: MotionFile) -> str | None:
    if x.shape == (f.length, f.dim):
        return None
    return f"has shape {x.shape}, but had ({f.length}, {f.dim}) when the split was scanned: the file changed"


_MASK64 = (1 << 64) - 1
IntOrArray = TypeVar("IntOrArray", int, np.ndarray)


def _splitmix64(x: IntOrArray) -> IntOrArray:
    """SplitMix64's finaliser, on a Python int or element-wise on a uint64 array (which wraps mod 2**64)."""
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


def crop_start(seed: int, epoch: int, index: int, span: int) -> int:
    """A start in [0, span), a pure function of (seed, epoch, index): no global RNG, any worker."""
    return _splitmix64(_epoch_key(seed, epoch) ^ index) % span


def crop_starts(seed: int, epoch: int, indices: np.ndarray, spans: np.ndarray) -> np.ndarray:
    """`crop_start` of many items at once: (n,) int64, element k = crop_start(seed, epoch, indices[k], spans[k])."""
    mixed = _splitmix64(np.asarray(indices, dtype=np.uint64) ^ np.uint64(_epoch_key(seed, epoch)))
    return (mixed % np.asarray(spans, dtype=np.uint64)).astype(np.int64)


def _epoch_key(seed: int, epoch: int) -> int:
    return _splitmix64(_splitmix64(seed & _MASK64) ^ epoch)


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

    def item_starts(self, indices: np.ndarray, epoch: int) -> np.ndarray:
        """(n,) int64: the frame of its motion where each item `(index, epoch)` of `indices` (n,)
        begins, as `__getitem__` crops it (0 for a whole motion or without `random_crop`)."""
        indices = np.asarray(indices, dtype=np.int64)
        if not self.random_crop:
            return np.zeros(len(indices), dtype=np.int64)
        spans = self.lengths[indices] - self.item_lengths[indices] + 1  # 1: the whole motion, start 0
        return crop_starts(self.seed, epoch, indices, spans)
