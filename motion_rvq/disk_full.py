"""A write that found no space left (a full disk or quota, or the file size limit), said as users
need it: which file, about how much room it needed (`NoSpaceLeft`), recognised in whatever form
it arrives (an OSError, or torch.save's zip writer finding its file short)."""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Any

import torch

DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)  # EFBIG: the file size limit (ulimit -f)


class NoSpaceLeft(OSError):
    """A write that found no space left (the disk or quota full, or the file size limit reached):
    the file, about how many bytes it needed, and `unwritten`, a file that could not be written
    afterwards either (the run's metrics.json)."""

    def __init__(
        self, path: str | os.PathLike | None, needed: int, unwritten: str | os.PathLike | None = None
    ):
        self.path = None if path is None else Path(path)
        self.needed = int(needed)
        self.unwritten = None if unwritten is None else Path(unwritten)
        what = f"writing {self.path}" if self.path is not None else "on the device"
        super().__init__(errno.ENOSPC, f"no space left {what} (about {max(needed / 1e6, 0.1):.1f} MB needed)")

    def __str__(self) -> str:
        return self.strerror

    def __reduce__(self) -> tuple:
        return type(self), (self.path, self.needed, self.unwritten)


def _chain(error: BaseException) -> list[BaseException]:
    """`error`, then the exception it was raised from (or while handling), and so on."""
    seen: list[BaseException] = []
    while error is not None and error not in seen:
        seen.append(error)
        error = error.__cause__ or error.__context__
    return seen


def is_disk_full(error: BaseException) -> bool:
    """True when `error` (or one it came from) says a write found no space: an OSError of
    `DISK_FULL_ERRNOS`, or torch.save's zip writer finding its file shorter than it wrote
    ("[enforce fail at inline_container.cc] ... unexpected pos")."""
    for e in _chain(error):
        if isinstance(e, NoSpaceLeft) or (isinstance(e, OSError) and e.errno in DISK_FULL_ERRNOS):
            return True
        if isinstance(e, RuntimeError) and "unexpected pos" in str(e):
            return True
    return False


def _file_being_written(error: BaseException) -> Path | None:
    """The file a failed write was writing: the `path` or `filename` argument of the innermost
    function of the traceback that has one (`atomic_write`, TensorBoard's event file writer),
    else the OSError's own filename."""
    for e in _chain(error):
        frames = []
        tb = e.__traceback__
        while tb is not None:
            frames.append(tb.tb_frame)
            tb = tb.tb_next
        for frame in reversed(frames):
            for name in ("path", "filename"):
                value = frame.f_locals.get(name)
                if isinstance(value, (str, bytes, os.PathLike)):
                    return Path(os.fsdecode(value))
        if isinstance(e, OSError) and isinstance(e.filename, (str, bytes, os.PathLike)):
            return Path(os.fsdecode(e.filename))
    return None


def _size(path: Path | None) -> int:
    try:
        return path.stat().st_size if path is not None else 0
    except OSError:
        return 0


def no_space_left(error: BaseException, next_write: Path | None = None) -> NoSpaceLeft | None:
    """`error` as a NoSpaceLeft, if it (or one it came from) is a write that found no space;
    else None. The room needed is the file's size, and at least `next_write`'s (a file written
    again next, e.g. a run's last.ckpt)."""
    for e in _chain(error):
        if isinstance(e, NoSpaceLeft):
            return e
    if not is_disk_full(error):
        return None
    path = _file_being_written(error)
    return NoSpaceLeft(path, max(_size(path), _size(next_write)))


def checkpoint_bytes(checkpoint: Any) -> int:
    """About the size of `checkpoint` as torch.save writes it: its tensors' bytes (a shared
    storage once), and a little for the rest."""
    storages: dict[tuple[int, int], int] = {}
    other = 0
    todo = [checkpoint]
    while todo:
        item = todo.pop()
        if isinstance(item, torch.Tensor):
            storage = item.untyped_storage()
            storages[(storage.data_ptr(), storage.nbytes())] = storage.nbytes()
        elif isinstance(item, dict):
            todo.extend(item.values())
            other += 64 * len(item)
        elif isinstance(item, (list, tuple)):
            todo.extend(item)
        else:
            other += 64
    return sum(storages.values()) + other
