"""Motions of a HumanML3D-layout directory: checked reading, feature storage, the Dataset.

    DATA_DIR/new_joint_vecs/<name>.npy   (T, D) float features
    DATA_DIR/<split>.txt                 one <name> per line
    DATA_DIR/Mean.npy, Std.npy           (D,) float32 normalisation statistics

Files are read by `read_npy_layout` (the header), `read_motion` and `read_stats_file`, never with
pickle and never past what the file holds: the header's magic, version, dict, shape and dtype are
checked, and its claimed data size matched against the file size, before any data is read. Every
file is checked in the main process (header, shape, dim, dtype, NaN/Inf), so that a bad file is
reported by name before any worker process starts; `check_motion_file` runs the same checks on one.
"""

from __future__ import annotations

import io
import math
import os
import re
import stat
import warnings
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from datamodules.names import name_problem

MOTION_DIR = "new_joint_vecs"
MEAN_FILE, STD_FILE = "Mean.npy", "Std.npy"


class MotionDataError(ValueError):
    """Bad data on disk or a bad data setting; the message says what, where, and what was expected."""


class BadMotionFile(MotionDataError):
    """One file that cannot be used: `reason` says why ("has dtype ..."), `str(e)` is "<path> <reason>"."""

    def __init__(self, reason: str, path: str | os.PathLike | None = None) -> None:
        self.reason, self.path = reason, None if path is None else Path(path)
        super().__init__(reason if path is None else f"{path} {reason}")


NPY_MAGIC = b"\x93NUMPY"
MAX_HEADER_BYTES = 10_000  # the largest header np.load parses without allow_pickle (numpy's default)
_HEADER_READERS = {  # format version -> (bytes of the header-length field, numpy's header parser)
    (1, 0): (2, np.lib.format.read_array_header_1_0),
    (2, 0): (4, np.lib.format.read_array_header_2_0),
    (3, 0): (4, np.lib.format.read_array_header_2_0),  # 2.0 with a UTF-8 header: only non-ASCII names differ
}
_DTYPE_KINDS = {"b": "booleans", "i": "integers", "u": "unsigned integers", "c": "complex numbers",
                "S": "bytes", "U": "strings", "V": "records or raw bytes", "M": "datetimes", "m": "timedeltas"}  # fmt: skip
_FINITE_CHUNK_BYTES = 1 << 24  # finite_problem converts this much at a time


@dataclass(frozen=True)
class NpyLayout:
    """A checked .npy header: the array's shape, dtype and order, and the byte offset of its data."""

    shape: tuple[int, ...]
    dtype: np.dtype
    fortran_order: bool
    offset: int

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.dtype.itemsize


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


def check_motion_name(name: str, where: str) -> str:
    """`name` if it is a plain file name, else a MotionDataError naming `where` it came from."""
    problem = name_problem(name)
    if problem is not None:
        raise MotionDataError(
            f"{where}: motion name {_clip(repr(name))} is not a plain file name ({problem}): expected a "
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
    names = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip():
            name = line.strip().removesuffix(".npy")
            names.append(check_motion_name(name, f"split file {path}, line {number}"))
    if not names:
        raise MotionDataError(f"split file {path} lists no motions: expected one motion name per line")
    return names


def _clip(text: object, limit: int = 160) -> str:
    """`text` on one line, at most `limit` characters (for messages that quote a file's contents)."""
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _fmt_int(n: int) -> str:
    return str(n) if n < 10**18 else f"~2^{n.bit_length() - 1}"


def _fmt_shape(shape: tuple[int, ...]) -> str:
    return f"({', '.join(map(_fmt_int, shape))}{',' if len(shape) == 1 else ''})"


def read_npy_layout(path: str | os.PathLike) -> NpyLayout:
    """The checked header of a .npy file, read without its data; never unpickles, never hangs.

    Reads at most MAX_HEADER_BYTES and a few more. BadMotionFile naming the file unless it is a
    regular file with the .npy magic, format version 1.0, 2.0 or 3.0, a header numpy parses into
    a shape of non-negative ints and a dtype without Python objects, and exactly the shape x
    itemsize bytes of data after the header: a claimed (10**12, 263) is caught from the file
    size, before anything is allocated.
    """

    def bad(what: str) -> BadMotionFile:
        return BadMotionFile(f"is not a valid .npy file: {what}", path)

    try:
        if not stat.S_ISREG(os.stat(path).st_mode):  # a FIFO would block open(); a device never ends
            raise BadMotionFile("is not a regular file, expected a .npy file", path)
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(12 + MAX_HEADER_BYTES)
    except FileNotFoundError as e:
        raise BadMotionFile("does not exist", path) from e
    except OSError as e:
        raise BadMotionFile(f"cannot be read ({_clip(e)})", path) from e
    if not head:
        raise bad("the file is empty (0 bytes)")
    if head[:6] != NPY_MAGIC:
        if NPY_MAGIC.startswith(head):
            raise bad(f"it ends after {len(head)} bytes, inside the magic string {NPY_MAGIC!r}")
        raise bad(f"it starts with {head[:8]!r}, expected the magic string {NPY_MAGIC!r}")
    if len(head) < 8:
        raise bad(f"it ends after {len(head)} bytes, inside the format version")
    version = (head[6], head[7])
    if version not in _HEADER_READERS:
        raise bad(f"format version {version[0]}.{version[1]}, expected 1.0, 2.0 or 3.0")
    field, parse = _HEADER_READERS[version]
    if len(head) < 8 + field:
        raise bad(f"it ends after {len(head)} bytes, inside the header length")
    length = int.from_bytes(head[8 : 8 + field], "little")
    offset = 8 + field + length
    if length > MAX_HEADER_BYTES:
        raise bad(f"its header claims {length} bytes, expected at most {MAX_HEADER_BYTES}")
    if len(head) < offset:
        raise bad(f"it ends after {len(head)} bytes, inside its {length}-byte header")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns on Python 2 headers and deprecated dtype codes
            shape, fortran_order, dtype = parse(io.BytesIO(head[8:offset]), max_header_size=MAX_HEADER_BYTES)
    except Exception as e:  # numpy raises ValueError, but ast / tokenize on a fuzzed header raise others
        why = re.sub(r" at 0x[0-9a-fA-F]+", "", f"{type(e).__name__}: {e}")  # no object addresses
        raise bad(f"its header is not a dict of descr, fortran_order and shape ({_clip(why)})") from e
    if not all(type(n) is int and n >= 0 for n in shape):
        raise bad(f"its header has shape {_clip(shape)}, expected non-negative integers")
    if dtype.hasobject:
        raise BadMotionFile(dtype_problem(dtype), path)
    layout = NpyLayout(tuple(shape), dtype, bool(fortran_order), offset)
    data = size - offset
    if data < layout.nbytes:
        raise bad(
            f"its header claims shape {_fmt_shape(layout.shape)} of {_clip(dtype)} ({_fmt_int(layout.nbytes)} "
            f"bytes of data), but only {data} bytes follow the {offset}-byte header (truncated?)"
        )
    if data > layout.nbytes:
        raise bad(
            f"{data - layout.nbytes} bytes follow the {layout.nbytes} bytes of data its header claims "
            f"(shape {layout.shape} of {_clip(dtype)}), expected the file to end there"
        )
    return layout


def read_npy_header(path: Path) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of a .npy file from its checked header (read_npy_layout), without its data."""
    layout = read_npy_layout(path)
    return layout.shape, layout.dtype


def dtype_problem(dtype: np.dtype) -> str | None:
    """Why `dtype` cannot hold features (a real float array is expected), or None."""
    if dtype.hasobject:
        return "holds Python objects (it needs pickle to load, never done here): expected a float array"
    if dtype.kind != "f":
        what = _DTYPE_KINDS.get(dtype.kind, "no floats")
        return f"has dtype {_clip(dtype)} ({what}), expected a float array (float32)"
    return None


def header_problem(shape: tuple[int, ...], dtype: np.dtype) -> str | None:
    """Why a (shape, dtype) cannot be a motion, or None. The feature dim is checked by the caller."""
    problem = dtype_problem(dtype)
    if problem is not None:
        return problem
    if len(shape) != 2:
        return f"has shape {shape}, expected (T, D): T frames of D features"
    if shape[0] == 0:
        return "has 0 frames, expected at least 1"
    if shape[1] == 0:
        return f"has shape {shape}: 0 features per frame, expected (T, D) with D >= 1"
    return None


def _read_data(path: str | os.PathLike, layout: NpyLayout, mmap: bool) -> np.ndarray:
    """The data of a file whose header is `layout`: read, or memory-mapped read-only if `mmap`."""
    order = "F" if layout.fortran_order else "C"
    count = math.prod(layout.shape)
    try:
        if mmap:
            return np.memmap(path, layout.dtype, "r", layout.offset, layout.shape, order)
        with open(path, "rb") as f:
            f.seek(layout.offset)
            data = np.fromfile(f, layout.dtype, count)
    except (OSError, ValueError) as e:
        raise BadMotionFile(f"cannot be read ({_clip(e)})", path) from e
    if data.size != count:
        raise BadMotionFile(
            f"is not a valid .npy file: it ended while being read ({data.size} of {count} values)", path
        )
    return data.reshape(layout.shape, order=order)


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
            scan.problems.append((path, e.reason))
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


def read_motion(path: str | os.PathLike, mmap: bool = False, *, check_finite: bool = True) -> np.ndarray:
    """The checked (T, D) array of a motion file, in its float dtype; memory-mapped (read-only) if `mmap`.

    BadMotionFile naming the file unless it is a valid .npy (read_npy_layout) of a (T, D) float
    array with T, D >= 1 (header_problem) and, with `check_finite`, no NaN/Inf as float32.
    """
    layout = read_npy_layout(path)
    problem = header_problem(layout.shape, layout.dtype)
    if problem is not None:
        raise BadMotionFile(problem, path)
    x = _read_data(path, layout, mmap)
    problem = finite_problem(x) if check_finite else None
    if problem is not None:
        raise BadMotionFile(problem, path)
    return x


def check_motion_file(path: str | os.PathLike, feature_dim: int | None = None) -> str | None:
    """None if `path` is a usable motion file (of `feature_dim` features, if given), else why not.

    The checks of setup, in its order (header and dtype, shape, feature dim, then the data for
    NaN/Inf), as one reason such as "has 0 frames, expected at least 1".
    """
    try:
        shape, dtype = read_npy_header(path)
        problem = header_problem(shape, dtype)
        if problem is None and feature_dim is not None and shape[1] != feature_dim:
            problem = f"has feature dim {shape[1]}, expected {feature_dim}"
        if problem is None:
            read_motion(path, mmap=True)
    except BadMotionFile as e:
        return e.reason
    return problem


def read_stats_file(path: Path, dim: int | None, positive: bool = False) -> np.ndarray:
    """A (D,) float32 statistics file (Mean.npy / Std.npy), checked: MotionDataError naming it if bad."""
    try:
        layout = read_npy_layout(path)
        problem = dtype_problem(layout.dtype)
        if problem is not None:
            raise BadMotionFile(problem, path)
        shape = layout.shape
        if len(shape) != 1 or shape[0] == 0 or (dim is not None and shape[0] != dim):
            want = f"({dim},)" if dim is not None else "(D,) with D >= 1"
            raise MotionDataError(
                f"{path} has shape {shape}, expected {want} to match the feature dim of the motions "
                f"(feature_dim / new_joint_vecs): are these another dataset's statistics? Delete {path.name} "
                f"to recompute it from the train split"
            )
        with np.errstate(over="ignore"):  # a float64 beyond float32 becomes Inf, reported below
            stats = np.asarray(_read_data(path, layout, mmap=False), dtype=np.float32)
    except BadMotionFile as e:
        raise MotionDataError(f"{e}: delete it to recompute the statistics from the train split") from e
    problem = finite_problem(stats[None])
    if problem is not None:
        raise MotionDataError(f"{path} {problem}")
    if positive and (stats <= 0).any():
        raise MotionDataError(
            f"{path} has entries <= 0 at dims {np.flatnonzero(stats <= 0)[:10].tolist()}: a std must be > 0"
        )
    return stats


def finite_problem(x: np.ndarray) -> str | None:
    """Where a (T, D) array holds NaN or Inf as float32 (what training sees: float64 1e39 is Inf), or None.

    Converts a chunk of frames at a time, so that a memory-mapped file is never copied whole.
    """
    rows = max(1, _FINITE_CHUNK_BYTES // max(1, 4 * math.prod(x.shape[1:])))
    count, first = 0, None
    with np.errstate(over="ignore", invalid="ignore"):
        for start in range(0, len(x), rows):
            bad = ~np.isfinite(np.asarray(x[start : start + rows], dtype=np.float32))
            if bad.any():
                count += int(bad.sum())
                if first is None:
                    t, d = np.argwhere(bad)[0]
                    first = (start + int(t), int(d))
    if first is None:
        return None
    return (
        f"contains NaN or Inf ({count} values as float32, first at frame {first[0]}, dim {first[1]}): "
        f"expected finite features"
    )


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
    buffer = torch.empty(sum(f.length for f in files), dim, dtype=torch.float32)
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
    features = buffer[:pos] if pos == len(buffer) else buffer[:pos].clone()
    return InMemoryFeatures(features, np.asarray(offsets, dtype=np.int64)), good, problems


def _changed_problem(x: np.ndarray, f: MotionFile) -> str | None:
    if x.shape == (f.length, f.dim):
        return None
    return f"has shape {x.shape}, but had ({f.length}, {f.dim}) when the split was scanned: the file changed"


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
    """One line per problem, paths relative to `root`, each ended by ";" (the last by "."), so
    that the clauses stay apart when a one-line error report joins the lines."""
    lines = [f"  {os.path.relpath(path, root)}: {reason.rstrip('.;')}" for path, reason in problems[:limit]]
    if len(problems) > limit:
        lines.append(f"  ... and {len(problems) - limit} more")
    return ";\n".join(lines) + "." if lines else ""
