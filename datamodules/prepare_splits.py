"""How `motion-rvq-prepare` splits the prepared files (by file, in a seeded order, or by the
user's lists), the motion name of a source file, and the error of the prepare step
(`PrepareError`)."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from datamodules.cache import SPLITS
from datamodules.names import list_file_text
from datamodules.npy import MotionDataError


class PrepareError(MotionDataError):
    """A setting or a source tree that cannot be prepared (one line)."""


def source_name(rel: str) -> str:
    """ "walks/a.bvh" -> "walks_a": the path relative to SRC without suffix, "/" -> "_"."""
    return str(Path(rel).with_suffix("")).replace(os.sep, "/").replace("/", "_")


def _split_keys(path: str) -> tuple[str, str, str]:
    """How a split list may name a file: its relative path, without suffix, or its motion name."""
    return (path, str(Path(path).with_suffix("")), source_name(path))


def check_split_lists(
    user_splits: dict[str, tuple[str, Path, int]], paths: Sequence[str], split_dir: str, src: Path
) -> None:
    """PrepareError for the first listed entry that names no file under SRC, or the first file
    that no list names."""
    known = {k for p in paths for k in _split_keys(p)}
    for entry, (_, list_file, line) in user_splits.items():
        if entry not in known:
            raise PrepareError(
                f"{list_file}, line {line}: {entry!r} names no .bvh/.npy/.npz file under {src}; expected a "
                "file's name, relative path, or relative path without suffix"
            )
    for path in paths:
        if not any(k in user_splits for k in _split_keys(path)):
            raise PrepareError(
                f"{src / path} is in none of {split_dir}/train.txt, val.txt, test.txt; expected every file "
                "listed once (by name, relative path, or relative path without suffix)"
            )


def assign_splits(
    paths: Sequence[str], options: Any, user_splits: dict[str, tuple[str, Path, int]] | None
) -> dict[str, str]:
    """Each prepared file's split: from the user's lists, or by the seeded order."""
    if user_splits is not None:  # every file is listed (check_split_lists)
        return {p: next(user_splits[k][0] for k in _split_keys(p) if k in user_splits) for p in paths}
    order = sorted(paths, key=lambda p: hashlib.sha256(f"{options.seed}\0{p}".encode()).hexdigest())
    counts = split_counts(len(order), options.split)
    bounds = np.cumsum([0, *counts])
    return {p: SPLITS[int(np.searchsorted(bounds, i, side="right")) - 1] for i, p in enumerate(order)}


def split_counts(n: int, shares: Sequence[float]) -> list[int]:
    """n files in three splits by `shares` (largest remainders), each split with a share >= 1
    when n allows, train >= 1."""
    total = float(sum(shares))
    raw = [n * s / total for s in shares]
    counts = [int(r) for r in raw]
    for i in sorted(range(3), key=lambda i: -(raw[i] - counts[i]))[: n - sum(counts)]:
        counts[i] += 1
    for i in (1, 2):
        if shares[i] > 0 and counts[i] == 0 and n >= 1 + sum(s > 0 for s in shares[1:]):
            donor = max(range(3), key=lambda j: counts[j])
            counts[donor] -= 1
            counts[i] += 1
    return counts


def read_split_dir(split_dir: Path) -> dict[str, tuple[str, Path, int]]:
    """The user's split lists: entry -> (split, file, line); train.txt required, val/test optional."""
    if not (split_dir / "train.txt").is_file():
        raise PrepareError(f"--split-dir {split_dir}: expected train.txt (and val.txt, test.txt) in it")
    entries: dict[str, tuple[str, Path, int]] = {}
    for split in SPLITS:
        path = split_dir / f"{split}.txt"
        if not path.is_file():
            continue
        try:
            text = list_file_text(path)
        except ValueError as e:
            raise PrepareError(str(e)) from None
        for number, line in enumerate(text.splitlines(), start=1):
            entry = line.strip()
            if not entry or entry.startswith("#"):
                continue
            if entry in entries:
                first = entries[entry]
                raise PrepareError(
                    f"{path}, line {number}: {entry!r} is listed already ({first[1]}, line {first[2]}); "
                    "expected each file in one split"
                )
            entries[entry] = (split, path, number)
    return entries
