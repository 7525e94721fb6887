"""BVH motion capture files: a checked parser and a writer (rotations and forward kinematics are in
`datamodules.bvh_kinematics`, and importable from here).

`read_bvh` / `parse_bvh` read the HIERARCHY (ROOT, JOINT and End Site blocks, OFFSET, CHANNELS
with the six channel names in any order, position channels on any joint) and the MOTION block
(its numbers parsed by numpy in chunks of lines, one frame a line). Every defect is a `BVHError`
whose message is one line, "<file>:<line>: <what>; expected <what>". `write_bvh` writes a file
that `read_bvh` reads back to the written precision.
"""

from __future__ import annotations

import os
import re
import stat
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datamodules.bvh_kinematics import (
    ORDERS,
    check_order,
    euler_to_matrix,
    forward_kinematics,
    rotations_to_euler,
)
from datamodules.npy import MotionDataError
from motion_rvq.atomic import atomic_write

__all__ = [
    "BVH", "CHANNELS", "ORDERS", "BVHError", "euler_to_matrix", "forward_kinematics", "parse_bvh", "read_bvh",
    "rotations_to_euler", "write_bvh",
]  # fmt: skip

CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_BY_KEY = {name.upper(): name for name in CHANNELS}
_NUMBER = re.compile(r"[+-]?(?:(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|nan|inf|infinity)", re.I)
_MOTION_LINE = re.compile(r"^[ \t]*MOTION[ \t]*$", re.M | re.I)
_FRAMES = re.compile(r"\s*Frames\s*:\s*(\S*)\s*", re.I)
_FRAME_TIME = re.compile(r"\s*Frame\s+Time\s*:\s*(\S*)\s*", re.I)
_CHUNK_LINES = 8192  # MOTION lines parsed by one np.loadtxt call
_BODY = "OFFSET, CHANNELS, JOINT, End Site or '}'"


class BVHError(MotionDataError):
    """A BVH file that cannot be read: str(e) is "<file>:<line>: <what>; expected <what>" on one line."""

    def __init__(self, path: object, line: int | None, what: str, expected: str) -> None:
        self.path, self.line, self.what, self.expected = str(path), line, what, expected
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {what}; expected {expected}".replace("\r", "\\r").replace("\n", "\\n"))


def _is_count(word: str) -> bool:
    return word.isascii() and word.isdigit() and len(word) <= 15


def _quote(word: str, limit: int = 40) -> str:
    return repr(word if len(word) <= limit else word[: limit - 3] + "...")


@dataclass(frozen=True, eq=False)
class BVH:
    """One parsed file: the joints in file order (ROOT first, end sites apart) and the motion."""

    path: str
    names: list[str]
    parents: np.ndarray  # (J,) int, -1 for the root
    offsets: np.ndarray  # (J, 3) float64, file units
    channels: list[tuple[str, ...]]  # per joint, in file order, e.g. ("Zrotation", "Xrotation", "Yrotation")
    end_sites: dict[int, np.ndarray]  # joint index -> (3,) offset of its End Site
    frame_time: float  # seconds
    motion: np.ndarray  # (T, total channels) float64

    @property
    def fps(self) -> float:
        """1 / frame_time, rounded to the nearest integer when within 1e-4 of it (0.0333333 -> 30.0)."""
        rate = 1.0 / self.frame_time
        nearest = round(rate)
        return float(nearest) if nearest >= 1 and abs(rate - nearest) <= 1e-4 * rate else rate

    def columns(self, joint: int) -> slice:
        """The columns of `motion` that hold `joint`'s channels."""
        start = sum(len(c) for c in self.channels[:joint])
        return slice(start, start + len(self.channels[joint]))


# ---------------------------------------------------------------------- the hierarchy


class _Words:
    """The whitespace-separated words of the hierarchy text with their line numbers, one at a time."""

    def __init__(self, header: str, path: str, end: str, end_line: int) -> None:
        self._items = ((w, n) for n, line in enumerate(header.split("\n"), 1) for w in line.split())
        self._peeked: tuple[str, int] | None = None
        self.path, self.end, self.end_line, self.line = path, end, end_line, 1

    def peek(self) -> tuple[str, int] | None:
        if self._peeked is None:
            self._peeked = next(self._items, None)
        return self._peeked

    def next(self, expected: str | None = None) -> str | None:
        """The next word (None at the end, or a BVHError saying `expected` when one is needed)."""
        item, self._peeked = self.peek(), None
        if item is None:
            if expected is None:
                return None
            raise BVHError(self.path, self.end_line, f"the hierarchy ends ({self.end})", expected)
        self.line = item[1]
        return item[0]

    def error(self, what: str, expected: str) -> BVHError:
        return BVHError(self.path, self.line, what, expected)

    def number(self, what: str) -> float:
        word = self.next(f"three numbers after {what}")
        if not _NUMBER.fullmatch(word) or not np.isfinite(float(word)):
            raise self.error(f"{_quote(word)} after {what}", f"three finite numbers after {what}")
        return float(word)


class _Block:
    """A ROOT, JOINT or End Site being read: its joint index (None for an End Site) and what it holds."""

    def __init__(self, joint: int | None, name: str, line: int) -> None:
        self.joint, self.name, self.line = joint, name, line
        self.offset: np.ndarray | None = None
        self.channels: tuple[str, ...] | None = None
        self.end_site = False


def _parse_hierarchy(header: str, path: str, end: str, end_line: int):
    words = _Words(header, path, end, end_line)
    first = words.next("HIERARCHY")
    if first.upper() != "HIERARCHY":
        raise words.error(f"the file starts with {_quote(first)}", "HIERARCHY as its first word")
    names, parents, offsets, channels, stack = [], [], [], [], []
    end_sites: dict[int, np.ndarray] = {}
    lines: dict[str, int] = {}  # joint name -> its line

    def open_block(keyword: str, parent: int) -> None:
        line, parts = words.line, []
        while (item := words.peek()) is not None and item[1] == line and item[0] != "{":
            parts.append(words.next())
        name = " ".join(parts)
        if not name:
            raise words.error(f"{keyword} without a name", f"a joint name after {keyword}")
        if name in lines:
            what = f"joint name {_quote(name)} again (first at line {lines[name]}): not a tree"
            raise words.error(what, "a new name for each joint")
        brace = words.next("'{' after the joint name")
        if brace != "{":
            raise words.error(f"{_quote(brace)} after {keyword} {_quote(name)}", "'{'")
        lines[name] = line
        stack.append(_Block(len(names), name, line))
        for values, value in ((names, name), (parents, parent), (offsets, None), (channels, None)):
            values.append(value)

    while (word := words.next()) is not None:
        key = word.upper()
        if not stack:
            if key == "ROOT" and not names:
                open_block("ROOT", -1)
            elif key == "ROOT":
                what = f"a second ROOT (the first at line {lines[names[0]]}): not one tree"
                raise words.error(what, "a single ROOT, then MOTION")
            elif key == "JOINT":
                raise words.error("JOINT outside a ROOT", "every JOINT inside the braces of the ROOT")
            elif key == "}":
                raise words.error("'}' that closes nothing: the braces are unbalanced", "MOTION")
            elif key == "MOTION":
                raise words.error("MOTION not on a line of its own", "MOTION alone on its line")
            else:
                raise words.error(f"unknown keyword {_quote(word)}", "MOTION" if names else "ROOT")
            continue
        block = stack[-1]
        if key == "}":
            if block.offset is None:
                what = "End Site" if block.joint is None else f"joint {_quote(block.name)}"
                raise words.error(f"{what} (line {block.line}) has no OFFSET", "OFFSET x y z in it")
            stack.pop()
            if block.joint is None:
                end_sites[stack[-1].joint] = block.offset
            else:
                offsets[block.joint] = block.offset
                channels[block.joint] = block.channels or ()
        elif key == "OFFSET":
            if block.offset is not None:
                raise words.error(f"a second OFFSET in {_quote(block.name)}", "one OFFSET per joint")
            block.offset = np.array([words.number("OFFSET") for _ in range(3)])
        elif block.joint is None:
            raise words.error(f"{_quote(word)} in an End Site", "OFFSET or '}'")
        elif key == "CHANNELS":
            if block.channels is not None:
                raise words.error(f"a second CHANNELS in {_quote(block.name)}", "one CHANNELS per joint")
            count = words.next("the number of channels (0 to 6)")
            if not _is_count(count) or int(count) > 6:
                raise words.error(f"channel count {_quote(count)}", "the number of channels (0 to 6)")
            found: list[str] = []
            for _ in range(int(count)):
                name = words.next(f"{count} channel names")
                channel = _CHANNEL_BY_KEY.get(name.upper())
                if channel is None:
                    raise words.error(f"unknown channel {_quote(name)}", f"one of {', '.join(CHANNELS)}")
                if channel in found:
                    raise words.error(f"{channel} twice in {_quote(block.name)}", "each channel at most once")
                found.append(channel)
            block.channels = tuple(found)
        elif key == "JOINT":
            open_block("JOINT", block.joint)
        elif key == "END":
            site = words.next("'End Site'")
            if site.upper() != "SITE":
                raise words.error(f"'End' followed by {_quote(site)}", "'End Site'")
            if block.end_site:
                raise words.error(f"a second End Site in joint {_quote(block.name)}", "at most one End Site")
            brace = words.next("'{' after End Site")
            if brace != "{":
                raise words.error(f"{_quote(brace)} after End Site", "'{'")
            block.end_site = True
            stack.append(_Block(None, f"End Site of {block.name}", words.line))
        elif key == "ROOT":
            raise words.error(f"a second ROOT inside joint {_quote(block.name)}", "JOINT")
        else:
            raise words.error(f"unknown keyword {_quote(word)}", _BODY)
    if stack:
        what = f"the hierarchy ends ({end}) inside {_quote(stack[-1].name)} (line {stack[-1].line})"
        raise BVHError(path, end_line, what + ": unbalanced braces", "'}' closing it")
    if not names:
        raise BVHError(path, end_line, "empty hierarchy", "ROOT <name> { ... } after HIERARCHY")
    return names, parents, offsets, channels, end_sites


# ---------------------------------------------------------------------- the motion block


def _next_line(text: str, pos: int, line: int) -> tuple[str | None, int, int]:
    """The next non-blank line after the newline at `pos`: (its text, its number, the position of its end)."""
    while pos < len(text):
        start = pos + 1
        pos = text.find("\n", start)
        pos = len(text) if pos < 0 else pos
        line += 1
        if not text[start:pos].isspace() and pos > start:
            return text[start:pos], line, pos
    return None, line, pos


def _parse_chunk(lines: list[str], width: int) -> np.ndarray | None:
    """The frames of `lines` as a (frames, width) array, or None where numpy cannot read them so."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data" for a chunk of blank lines
            values = np.loadtxt(lines, dtype=np.float64, comments=None, ndmin=2)
    except Exception:  # numpy's parser refused the text: _parse_slowly finds and names the line
        return None
    if len(values) == 0:
        return np.empty((0, width))
    return values if values.shape[1] == width else None


def _parse_slowly(lines: list[str], first_line: int, frames_before: int, path, labels) -> np.ndarray:
    """The frames of `lines`, word by word: the values, or a BVHError naming the first bad line."""
    rows, width = [], len(labels)
    for i, line in enumerate(lines):
        words = line.split()
        if not words:
            continue
        frame = frames_before + len(rows) + 1
        for k, word in enumerate(words):
            if not _NUMBER.fullmatch(word):
                column = f" ({labels[k]})" if k < width else ""
                raise BVHError(path, first_line + i, f"{_quote(word)} in frame {frame}{column}", "numbers")
        if len(words) != width:
            what = f"frame {frame} has {len(words)} values"
            raise BVHError(path, first_line + i, what, f"{width}, one per channel")
        rows.append([float(w) for w in words])
    return np.array(rows, dtype=np.float64).reshape(-1, width)


def _line_of_frame(lines: list[str], first_line: int, frame: int) -> int:
    """The line number of the `frame`-th (0-based) non-blank line of `lines`."""
    seen = -1
    for i, line in enumerate(lines):
        seen += bool(line) and not line.isspace()
        if seen == frame:
            return first_line + i
    return first_line + len(lines) - 1


def _parse_motion(text: str, start: int, first_line: int, declared: int, frames_line: int, path, labels):
    """The (declared, channels) frames of the MOTION block at text[start:] (line `first_line` on)."""
    width = len(labels)
    lines = text[start:].split("\n") if start < len(text) else []
    chunks: list[np.ndarray] = []
    frames = 0
    for a in range(0, len(lines), _CHUNK_LINES):
        part = lines[a : a + _CHUNK_LINES]
        values = _parse_chunk(part, width)
        if values is None:
            values = _parse_slowly(part, first_line + a, frames, path, labels)
        if frames + len(values) > declared:
            line = _line_of_frame(part, first_line + a, declared - frames)
            raise BVHError(path, line, f"more frames than 'Frames:' at line {frames_line}", f"{declared}")
        chunks.append(values)
        frames += len(values)
    if frames < declared:
        last = max((i for i, line in enumerate(lines) if line and not line.isspace()), default=-1)
        what = f"truncated MOTION block: the file ends after {frames} frames"
        raise BVHError(path, first_line + last, what, f"{declared} ('Frames:' at line {frames_line})")
    motion = np.concatenate(chunks) if len(chunks) > 1 else chunks[0]
    bad = ~np.isfinite(motion)
    if bad.any():
        frame, k = (int(i) for i in np.argwhere(bad)[0])
        what = f"frame {frame + 1} holds {motion[frame, k]} ({labels[k]})"
        raise BVHError(path, _line_of_frame(lines, first_line, frame), what, "finite numbers")
    return motion


def parse_bvh(text: str, path: str | os.PathLike = "<string>") -> BVH:
    """The BVH file `text` (read from `path`, named in errors); BVHError for any defect."""
    path = str(path)
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    text = text.removeprefix("\ufeff")
    if not text or text.isspace():
        raise BVHError(path, 1, "the file is empty", "HIERARCHY")
    motion = _MOTION_LINE.search(text)
    header = text if motion is None else text[: motion.start()]
    end_line = header.count("\n") + 1 if motion else text.rstrip().count("\n") + 1
    end = "at end of file" if motion is None else f"at MOTION, line {end_line}"
    names, parents, offsets, channels, end_sites = _parse_hierarchy(header, path, end, end_line)
    if motion is None:
        raise BVHError(path, end_line, "the file ends after the hierarchy", "MOTION, Frames: and Frame Time:")
    labels = [f"{n} {c}" for n, cs in zip(names, channels, strict=True) for c in cs]
    if not any(channels):
        raise BVHError(path, end_line, "the hierarchy has no channels", "CHANNELS in at least one joint")
    line, frames_line, pos = _next_line(text, motion.end(), end_line)
    count = _FRAMES.fullmatch(line or "")
    if count is None or not _is_count(count[1]) or int(count[1]) < 1:
        raise BVHError(path, frames_line, f"{_quote(line or '')} after MOTION", "'Frames: <count>' >= 1")
    line, time_line, pos = _next_line(text, pos, frames_line)
    step = _FRAME_TIME.fullmatch(line or "")
    if step is None or not _NUMBER.fullmatch(step[1]) or not 0 < float(step[1]) < np.inf:
        raise BVHError(path, time_line, f"{_quote(line or '')} after Frames:", "'Frame Time: <seconds>' > 0")
    frames = _parse_motion(text, pos + 1, time_line + 1, int(count[1]), frames_line, path, labels)
    parents, offsets = np.array(parents, dtype=np.int64), np.array(offsets, dtype=np.float64).reshape(-1, 3)
    return BVH(path, names, parents, offsets, channels, end_sites, float(step[1]), frames)


def read_bvh(path: str | os.PathLike) -> BVH:
    """The BVH file at `path` (UTF-8, else Latin-1); BVHError naming it when it cannot be read."""
    try:
        mode = os.stat(path).st_mode
        if not stat.S_ISREG(mode):
            raise BVHError(path, None, "is not a regular file", "a BVH file")
        data = Path(path).read_bytes()
    except OSError as e:
        raise BVHError(path, None, f"cannot be read ({e.strerror or e})", "a readable BVH file") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    return parse_bvh(text, path)


# ---------------------------------------------------------------------- writing


def _check_rig(path, names, parents, offsets, angles, root, orders, fps) -> None:
    """ValueError naming what write_bvh cannot write."""
    count, frames = len(names), angles.shape[0] if angles.ndim else 0
    problems = []
    if len(set(names)) != count or any(not n or re.search(r"\s|[{}]", n) for n in names):
        problems.append("names must be unique, non-empty, without whitespace or braces")
    if parents.shape != (count,) or count == 0 or parents[0] != -1:
        problems.append(f"parents must be ({count},) with parents[0] = -1")
    elif any(not 0 <= parents[j] < j for j in range(1, count)):
        problems.append("parents must have 0 <= parents[j] < j for j > 0")
    if offsets.shape != (count, 3):
        problems.append(f"offsets must be ({count}, 3), not {offsets.shape}")
    if angles.ndim != 3 or angles.shape[1:] != (count, 3) or frames < 1:
        problems.append(f"euler_degrees must be (T >= 1, {count}, 3), not {angles.shape}")
    if root.shape != (frames, 3):
        problems.append(f"root_positions must be ({frames}, 3), not {root.shape}")
    if len(orders) != count:
        problems.append(f"orders must be one string or {count}, not {len(orders)}")
    if not all(np.isfinite(a).all() for a in (offsets, angles, root)):
        problems.append("offsets, angles and root positions must be finite")
    if not 0 < fps < np.inf:
        problems.append(f"fps must be positive, not {fps}")
    if problems:
        raise ValueError(f"write_bvh({path}): " + "; ".join(problems))


def write_bvh(
    path, names, parents, offsets, euler_degrees, orders, root_positions, fps, *, precision=9, end_sites=None
) -> Path:
    """Write a BVH file (atomically) that read_bvh reads back to `precision` decimals.

    euler_degrees (T, J, 3) in each joint's `orders[j]` (one string for all, or one per joint:
    "ZXY" -> channels Zrotation Xrotation Yrotation); root_positions (T, 3) are the root's position
    channels (positions then rotations: 6 channels; the others 3), added to offsets[0]. parents[0]
    is -1, 0 <= parents[j] < j. Joints go depth first, children in index order (the order read_bvh
    returns: match by name); each leaf gets an End Site, offset `end_sites[j]` (or zeros).
    """
    names = [str(n) for n in names]
    count = len(names)
    parents, offsets = np.asarray(parents, dtype=np.int64).reshape(-1), np.asarray(offsets, dtype=np.float64)
    angles, root = np.asarray(euler_degrees, dtype=np.float64), np.asarray(root_positions, dtype=np.float64)
    orders = [orders] * count if isinstance(orders, str) else list(orders)
    frames = angles.shape[0] if angles.ndim else 0
    _check_rig(path, names, parents, offsets, angles, root, orders, fps)
    orders = [check_order(o) for o in orders]
    children = [[k for k in range(1, count) if parents[k] == j] for j in range(count)]

    def triple(v) -> str:
        return " ".join(f"{float(x):.{precision}f}" for x in v)

    lines, order, stack = ["HIERARCHY"], [], [(0, 0, False)]
    while stack:
        j, depth, closing = stack.pop()
        pad = "  " * depth
        if closing:
            if not children[j]:
                site = triple((end_sites or {}).get(j, np.zeros(3)))
                lines += [f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET {site}", f"{pad}  }}"]
            lines.append(pad + "}")
            continue
        order.append(j)
        channels = [*CHANNELS[:3]] * (j == 0) + [f"{a}rotation" for a in orders[j]]
        kind, listed = "JOINT" if j else "ROOT", f"{len(channels)} {' '.join(channels)}"
        lines += [f"{pad}{kind} {names[j]}", pad + "{", f"{pad}  OFFSET {triple(offsets[j])}"]
        lines.append(f"{pad}  CHANNELS {listed}")
        stack.append((j, depth, True))
        stack += [(child, depth + 1, False) for child in reversed(children[j])]
    lines += ["MOTION", f"Frames: {frames}", f"Frame Time: {1.0 / fps!r}"]
    data = np.concatenate([root, angles[:, order].reshape(frames, -1)], axis=1)
    row = " ".join([f"%.{precision}f"] * data.shape[1])

    def write(f) -> None:
        f.write(("\n".join(lines) + "\n").encode())
        for a in range(0, frames, 4096):
            f.write("".join(row % tuple(r) + "\n" for r in data[a : a + 4096].tolist()).encode())

    return atomic_write(path, write)
