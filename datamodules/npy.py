"""Checked reading of .npy files (motions, Mean/Std): never with pickle, never past what the file holds.

`read_npy_layout` checks the header's magic, version, dict, shape and dtype, and matches its
claimed data size against the file size, before any data is read; `read_motion` and
`read_stats_file` then read the data and check it (shape, dtype, NaN/Inf); `check_motion_file`
runs the checks of a motion on one file. Imports nothing heavy (no torch).
"""

from __future__ import annotations

import io
import math
import os
import re
import stat
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np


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


def one_line(text: object, limit: int = 160) -> str:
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
        raise BadMotionFile(f"cannot be read ({one_line(e)})", path) from e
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
        raise bad(f"its header is not a dict of descr, fortran_order and shape ({one_line(why)})") from e
    if not all(type(n) is int and n >= 0 for n in shape):
        raise bad(f"its header has shape {one_line(shape)}, expected non-negative integers")
    if dtype.hasobject:
        raise BadMotionFile(dtype_problem(dtype), path)
    layout = NpyLayout(tuple(shape), dtype, bool(fortran_order), offset)
    data = size - offset
    if data < layout.nbytes:
        raise bad(
            f"its header claims shape {_fmt_shape(layout.shape)} of {one_line(dtype)} ({_fmt_int(layout.nbytes)} "
            f"bytes of data), but only {data} bytes follow the {offset}-byte header (truncated?)"
        )
    if data > layout.nbytes:
        raise bad(
            f"{data - layout.nbytes} bytes follow the {layout.nbytes} bytes of data its header claims "
            f"(shape {layout.shape} of {one_line(dtype)}), expected the file to end there"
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
        return f"has dtype {one_line(dtype)} ({what}), expected a float array (float32)"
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
        raise BadMotionFile(f"cannot be read ({one_line(e)})", path) from e
    if data.size != count:
        raise BadMotionFile(
            f"is not a valid .npy file: it ended while being read ({data.size} of {count} values)", path
        )
    return data.reshape(layout.shape, order=order)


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
