"""Motion names as file names: a name from a split file or a command line never leaves its directory.

Split files come with downloaded data, so their lines are untrusted input: `../../x` or `/abs/x`
would make `DIR / f"{name}.npy"` read or write outside DIR. Every name is checked with
`name_problem` before it becomes a path, and every command's output path with `inside`.
Imports nothing heavy (no torch), so any command may use it.
"""

from __future__ import annotations

import os
from pathlib import Path


def name_problem(name: str) -> str | None:
    """Why `name` is not a plain file name (it would reach outside its directory), or None.

    A plain name is not empty, not "." or "..", holds no path separator ("/" or a backslash)
    and no NUL, and is not absolute: `directory / f"{name}.npy"` then stays inside `directory`.
    """
    if not name:
        return "it is empty"
    if "\0" in name:
        return "it holds a NUL character"
    if "/" in name or "\\" in name:
        return "it holds a path separator"
    if name in (".", ".."):
        return f"{name!r} names a directory"
    if os.path.isabs(name) or os.path.splitdrive(name)[0]:
        return "it is an absolute path"
    return None


def inside(path: str | os.PathLike, root: str | os.PathLike) -> bool:
    """True when `path`, symbolic links resolved, lies inside the directory `root` (resolved too)."""
    return Path(path).resolve().is_relative_to(Path(root).resolve())


def list_file_text(path: Path) -> str:
    """The text of a list of names (a split file): UTF-8, a byte-order mark (Windows editors' "UTF-8
    with BOM") not part of the first name; else a ValueError "<path> is not UTF-8 text (...)"."""
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path} is not UTF-8 text ({e.reason} at byte {e.start})") from None
