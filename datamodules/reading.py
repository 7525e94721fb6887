"""A data directory's splits read for MotionDataModule: headers scanned, files checked, Mean/Std.

Each split's file list and headers are scanned once (`scan_split`), before any data is read;
then every file's data is read and checked in the main process (`datamodules.dataset.read_features`),
so that a bad file is reported by name before any worker process starts. `SplitReader` applies
the datamodule's rules: one feature dim for all splits, bad files an error or (on_bad_file="skip")
left out, Mean/Std read or computed from the train split and written.
"""

from __future__ import annotations

import logging
import os
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datamodules.dataset import (
    MEAN_FILE,
    STD_FILE,
    Features,
    MotionFile,
    motion_path,
    read_features,
    read_split,
)
from datamodules.npy import BadMotionFile, MotionDataError, header_problem, read_npy_header, read_stats_file
from datamodules.stats import compute_mean_std
from motion_rvq.atomic import save_npy_atomic
from motion_rvq.features.layout import layout_for_dim

log = logging.getLogger(__name__)

# The feature dims of the data groups that set a dataset's frame rate and lengths with its dim.
DATASET_DIMS = {263: "humanml3d", 251: "kit"}


@dataclass
class SplitScan:
    """The headers of a split's files: usable `files`, and `problems` as (path, reason)."""

    split: str
    listed: int
    files: list[MotionFile] = field(default_factory=list)
    problems: list[tuple[Path, str]] = field(default_factory=list)


@dataclass
class RawSplit:
    """A split's checked files and their (not yet normalised) features."""

    split: str
    listed: int
    bad: int
    files: list[MotionFile]
    features: Features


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


def majority_dim(files: Sequence[MotionFile]) -> int | None:
    """The feature dim more than half of `files` have, or None."""
    dim = common_dim(files)
    return dim if dim is not None and 2 * sum(f.dim == dim for f in files) > len(files) else None


def format_problems(problems: Sequence[tuple[Path, str]], root: Path, limit: int = 50) -> str:
    """One line per problem, paths relative to `root`, each ended by ";" (the last by "."), so
    that the clauses stay apart when a one-line error report joins the lines."""
    lines = [f"  {os.path.relpath(path, root)}: {reason.rstrip('.;')}" for path, reason in problems[:limit]]
    if len(problems) > limit:
        lines.append(f"  ... and {len(problems) - limit} more")
    return ";\n".join(lines) + "." if lines else ""


class SplitReader:
    """The splits of `data_dir` (role -> split name in `splits`) as MotionDataModule reads them.

    The feature dim is `dim` (data.feature_dim) when given, else that of Mean.npy/Std.npy, else
    the most common one in the first split read; a split whose files mostly have another dim is
    an error saying where the expected one came from. Bad files are an error listing them, or
    with on_bad_file="skip" are left out and added to `skipped`.
    """

    def __init__(
        self, data_dir: Path, splits: Mapping[str, str], *, dim: int | None, mmap: bool, on_bad_file: str
    ) -> None:
        self.data_dir, self.splits, self.mmap, self.on_bad_file = data_dir, splits, mmap, on_bad_file
        self.dim, self.dim_source = dim, "data.feature_dim"
        self.mean: np.ndarray | None = None
        self.std: np.ndarray | None = None
        self._scans: dict[str, SplitScan] = {}

    def stats(self) -> tuple[np.ndarray, np.ndarray]:
        if self.mean is None or self.std is None:
            raise RuntimeError("Mean/Std are known after setup() reads the data")
        return self.mean, self.std

    def scan(self, role: str) -> SplitScan:
        """The split's file list and headers, read once."""
        if role not in self._scans:
            self._scans[role] = scan_split(self.data_dir, self.splits[role])
        return self._scans[role]

    def check_given_dim(self) -> None:
        """A data.feature_dim that most train motions do not have is the config's mistake: say
        so before any statistics file is compared with it."""
        if self.dim is None or self.dim_source != "data.feature_dim":
            return
        scan = self.scan("train")
        majority = majority_dim(scan.files)
        if majority not in (None, self.dim):
            known = DATASET_DIMS.get(majority)  # KIT-ML's under data=humanml3d: its fps and lengths too
            fix = f"use data={known}" if known else f"set data.feature_dim={majority}"
            raise MotionDataError(
                f"data.feature_dim={self.dim}: the motions of {self.data_dir} have {majority} features "
                f"(e.g. {next(f.path for f in scan.files if f.dim == majority)}); {fix} "
                "or point data.data_dir at the matching dataset"
            )

    def read(self, role: str, skipped: list[tuple[Path, str]]) -> RawSplit:
        """Scan, check the feature dim, read and check the data of one split."""
        scan = self.scan(role)
        if self.dim is None:
            self.dim, self.dim_source = common_dim(scan.files), f"the most common dim in {scan.split}.txt"
        elif (majority := majority_dim(scan.files)) not in (None, self.dim):
            example = next(f for f in scan.files if f.dim == majority)
            fix = (
                "delete them to recompute them from the train split"
                if self.dim_source.startswith(MEAN_FILE)
                else "set data.feature_dim (263 HumanML3D, 251 KIT-ML)"
            )
            raise MotionDataError(
                f"the motions of the {scan.split} split have {majority} features (e.g. {example.path}), but "
                f"{self.dim} are expected (from {self.dim_source}): {fix}, or point data.data_dir at the "
                f"matching dataset"
            )
        problems = scan.problems + [
            (f.path, f"has feature dim {f.dim}, expected {self.dim} (from {self.dim_source})")
            for f in scan.files
            if f.dim != self.dim
        ]
        features, files, unreadable = read_features([f for f in scan.files if f.dim == self.dim], self.mmap)
        problems += unreadable
        if problems and self.on_bad_file == "error":
            raise MotionDataError(
                f"{len(problems)} bad motion file(s) in the {scan.split} split of {self.data_dir}:\n"
                f"{format_problems(problems, self.data_dir)}\n"
                f"Fix or remove them, or set data.on_bad_file=skip to leave them out."
            )
        skipped.extend(problems)
        return RawSplit(scan.split, scan.listed, len(problems), files, features)

    def load_stats(self, skipped: list[tuple[Path, str]]) -> dict[str, RawSplit]:
        """Read Mean/Std, or compute them from the train split and write the missing file(s).

        Returns the train split if it had to be read for that, so that setup does not read it twice.
        """
        paths = self.data_dir / MEAN_FILE, self.data_dir / STD_FILE
        if all(p.is_file() for p in paths):
            if self.dim is None:
                self.dim_source = f"{MEAN_FILE}/{STD_FILE}"
            self.mean = read_stats_file(paths[0], self.dim)
            self.dim = self.mean.shape[0]
            self.std = read_stats_file(paths[1], self.dim, positive=True)
            return {}
        train = self.read("train", skipped)
        if not train.files:
            raise MotionDataError(
                f"cannot compute {MEAN_FILE}/{STD_FILE}: the {train.split} split of {self.data_dir} has no valid motions"
            )
        try:
            mean, std = compute_mean_std(train.features.raw_motions(), layout_for_dim(train.files[0].dim))
        except ValueError as e:
            raise MotionDataError(
                f"cannot compute {STD_FILE} from the {train.split} split ({e}): put {MEAN_FILE} and {STD_FILE} "
                f"(shape ({self.dim},)) in {self.data_dir}"
            ) from e
        computed = {paths[0]: mean, paths[1]: std}
        for path, values in computed.items():
            if path.is_file():  # half a pair (e.g. an interrupted write): keep the file that is there
                computed[path] = read_stats_file(path, self.dim, positive=path.name == STD_FILE)
                continue
            try:
                save_npy_atomic(path, values)
            except OSError as e:
                raise MotionDataError(
                    f"cannot write {path} ({e}): make {self.data_dir} writable or provide the file"
                ) from e
            log.info(
                "wrote %s, computed from the %d motions of the %s split", path, len(train.files), train.split
            )
        self.mean, self.std = computed[paths[0]], computed[paths[1]]
        return {"train": train}
