"""Datasets built by the project itself, written once in the HumanML3D layout and cached.

A builder (`datamodules.synthetic`, `datamodules.demo`) turns its source into joint positions
(T, 22, 3) and a split of their names, a `MotionSet`; `build_cached` does the rest, the same
way for every builder:

```
data_dir/new_joint_vecs/<name>.npy   (T-1, 263) float32   joints_to_features(joints)
data_dir/new_joints/<name>.npy       (T-1, 22, 3) float32 normalize_motion_positions(joints)[:-1]
data_dir/{train,val,test,train_val,all}.txt               one name per line
data_dir/Mean.npy, Std.npy           (263,) float32       compute_mean_std over the train split
data_dir/builder.json                the manifest, written last
```

A `MotionSet` may name another skeleton (`"kit21"`: (T, 21, 3) joints, 251 dims) and carry
extra JSON files (`extra_files`, e.g. `motion-rvq-prepare`'s `index.json`), written with the
rest; the manifest's summary lists them and a build without them is incomplete.

`new_joints` holds what `recover_joints` gives back from `new_joint_vecs` (as HumanML3D's own
`new_joints` does), so a check or a render needs no feature code.

Caching: the manifest records the builder's name and version, its parameters, a fingerprint
of its source data and one of the code that turns it into features (this module, the
builder's modules and `motion_rvq.features`). A call whose manifest matches and whose files
all exist returns at once; anything else rebuilds, and logs one line saying where it builds and
why (first use, an empty directory, or something changed). A build writes into a temporary
sibling directory (`.<name>.tmp-*`) and is swapped in by rename, so an interrupted build never
leaves a directory that passes as complete, and it runs under an exclusive `fcntl.flock` on the
sibling `.<name>.lock`, so concurrent builders (DDP ranks, sweep jobs) wait for one another
and the later ones find the work done. A directory without a manifest that holds files (a
user's own HumanML3D copy, say) is never replaced.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import motion_rvq.features
from datamodules.names import name_problem
from datamodules.stats import compute_mean_std
from motion_rvq.atomic import save_json_atomic, save_npy_atomic, save_text_atomic
from motion_rvq.features import joints_to_features, normalize_motion_positions

try:  # POSIX; elsewhere builds are not serialised between processes
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

MANIFEST = "builder.json"
SPLITS = ("train", "val", "test")
FEATURES_DIR = "new_joint_vecs"
JOINTS_DIR = "new_joints"
_FINGERPRINTED_KEYS = ("builder", "version", "params", "source_fingerprint", "code_fingerprint")
_MKDTEMP_RANDOM_CHARS = 8  # tempfile.mkdtemp names are the prefix and 8 random characters
BATCH_MOTIONS = 256  # motions of one length through the feature pipeline at a time (bounds memory)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MotionSet:
    """What a builder makes: joint positions by name and the split each name belongs to.

    joints: name -> (T, 22, 3) metres, Y up, anywhere on the floor and facing anywhere (the
    feature pipeline normalises both); T >= 2. splits: "train", "val", "test" -> names, each
    name in exactly one split; train non-empty. skeleton: the joints' skeleton ("smpl22", or
    "kit21": (T, 21, 3) in KIT-ML's millimetres). extra_files: file name -> JSON-serialisable
    object, written beside the layout's files.
    """

    joints: Mapping[str, np.ndarray]
    splits: Mapping[str, Sequence[str]]
    fps: float = 20.0
    skeleton: str = "smpl22"
    extra_files: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if set(self.splits) != set(SPLITS):
            raise ValueError(f"splits: expected the keys {list(SPLITS)}, got {sorted(self.splits)}")
        if not self.splits["train"]:
            raise ValueError("splits: the train split is empty; Mean/Std are computed from it")
        listed = [name for split in SPLITS for name in self.splits[split]]
        unsafe = [name for name in listed if name_problem(name) is not None]
        if unsafe:
            raise ValueError(f"splits: motion names must be plain file names, got {unsafe[:5]}")
        if len(listed) != len(set(listed)):
            raise ValueError("splits: a motion name appears more than once across train/val/test")
        if set(listed) != set(self.joints):
            missing = sorted(set(self.joints) - set(listed))[:5]
            unknown = sorted(set(listed) - set(self.joints))[:5]
            raise ValueError(f"splits do not cover the motions: unsplit {missing}, unknown {unknown}")
        bad_extra = [n for n in self.extra_files if name_problem(n) is not None or not n.endswith(".json")]
        if bad_extra or MANIFEST in self.extra_files:
            raise ValueError(
                f"extra_files: expected plain *.json file names other than {MANIFEST}, got {bad_extra}"
            )


def build_cached(
    data_dir: str | os.PathLike,
    *,
    builder: str,
    version: int,
    params: Mapping[str, Any],
    source_fingerprint: str,
    make: Callable[[], MotionSet],
    code_files: Sequence[str | os.PathLike] = (),
) -> Path:
    """Write `make()` into `data_dir` in the HumanML3D layout unless an identical build is there.

    params: JSON-serialisable builder parameters (tuples become lists); source_fingerprint:
    identifies the source data; code_files: the builder's own source files, fingerprinted
    with this module and `motion_rvq.features`. Returns the absolute `data_dir`.
    """
    data_dir = Path(data_dir).expanduser().absolute()
    if data_dir.is_symlink():  # a dataset kept on another disk: built where the link leads
        data_dir = data_dir.resolve()
    if data_dir.exists() and not data_dir.is_dir():
        raise FileExistsError(
            f"{data_dir} is a file: expected a directory (new, empty, or a build of this builder)"
        )
    expected = expected_manifest(builder, version, params, source_fingerprint, code_files)
    if is_complete(data_dir, expected):
        return data_dir
    with _exclusive_lock(lock_path(data_dir), f"the {builder} data in {data_dir}"):
        if is_complete(data_dir, expected):  # another process built it while we waited
            return data_dir
        _refuse_foreign_directory(data_dir, builder)
        _remove_leftovers(data_dir)
        log.info("building the %s data in %s (%s)", builder, data_dir, _why_building(data_dir))
        staging = Path(tempfile.mkdtemp(prefix=f".{data_dir.name}.tmp-", dir=data_dir.parent))
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(staging, 0o777 & ~mask)  # mkdtemp's 0700 would make the dataset private
        try:
            summary = write_motion_set(staging, make())
            save_json_atomic(staging / MANIFEST, {**expected, "summary": summary})
            _swap_in(staging, data_dir)
        finally:
            shutil.rmtree(staging, ignore_errors=True)  # gone already after a successful swap
    return data_dir


def expected_manifest(
    builder: str,
    version: int,
    params: Mapping[str, Any],
    source_fingerprint: str,
    code_files: Sequence[str | os.PathLike] = (),
) -> dict[str, Any]:
    """The manifest fields a cached build must match (JSON-normalised)."""
    manifest = {"builder": builder, "version": int(version), "params": dict(params)}
    manifest |= {"source_fingerprint": source_fingerprint, "code_fingerprint": code_fingerprint(code_files)}
    return json.loads(json.dumps(manifest))


def code_fingerprint(code_files: Sequence[str | os.PathLike] = ()) -> str:
    """sha256 over the feature pipeline's sources, this module and `code_files`."""
    files = [*sorted(Path(motion_rvq.features.__file__).parent.glob("*.py")), Path(__file__)]
    files += sorted(Path(f) for f in code_files)
    return fingerprint_files(files, root=None)


def fingerprint_files(files: Sequence[Path], root: Path | None) -> str:
    """sha256 over each file's name (relative to `root`, else its base name), size and contents."""
    digest = hashlib.sha256()
    for path in files:
        name = path.relative_to(root).as_posix() if root is not None else path.name
        data = path.read_bytes()
        digest.update(f"{name}\0{len(data)}\0".encode())
        digest.update(hashlib.sha256(data).digest())
    return "sha256:" + digest.hexdigest()


def read_manifest(data_dir: str | os.PathLike) -> dict[str, Any] | None:
    """The manifest of `data_dir`, or None when there is none (or it cannot be read)."""
    try:
        return json.loads((Path(data_dir) / MANIFEST).read_text())
    except (OSError, ValueError):
        return None


def is_complete(data_dir: str | os.PathLike, expected: Mapping[str, Any]) -> bool:
    """True when `data_dir` holds a finished build whose manifest matches `expected`.

    Finished: the manifest exists, its fingerprinted fields equal `expected`'s, and Mean.npy,
    Std.npy, the split files and both .npy files of every listed motion exist.
    """
    data_dir = Path(data_dir)
    manifest = read_manifest(data_dir)
    if manifest is None or any(manifest.get(k) != expected.get(k) for k in _FINGERPRINTED_KEYS):
        return False
    try:
        names = [n for split in SPLITS for n in _read_names(data_dir / f"{split}.txt")]
        if len(names) != manifest.get("summary", {}).get("motions"):
            return False
        if any(name_problem(n) is not None for n in names):  # edited split files: rebuild them
            return False
    except OSError:
        return False
    required = [data_dir / "Mean.npy", data_dir / "Std.npy"]
    required += [data_dir / str(n) for n in manifest.get("summary", {}).get("extra_files", [])]
    required += [data_dir / sub / f"{n}.npy" for n in names for sub in (FEATURES_DIR, JOINTS_DIR)]
    return all(p.is_file() for p in required)


def lock_path(data_dir: Path) -> Path:
    """The lock file beside `data_dir` (beside, not inside: the directory itself is swapped)."""
    return data_dir.parent / f".{data_dir.name}.lock"


@contextlib.contextmanager
def _exclusive_lock(path: Path, building: str) -> Iterator[None]:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle = open(path, "a+b")  # closed by the with below
    except PermissionError as e:
        raise PermissionError(
            f"cannot build {building}: {e.filename or path.parent} is not writable; set "
            "MOTION_RVQ_DATA_DIR (the data cache) or data.data_dir to a writable directory"
        ) from None
    with handle:
        if fcntl is not None:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            if fcntl is not None:
                fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


# what write_motion_set writes at the top of a build (its extra files are *.json)
BUILT_ENTRIES = {FEATURES_DIR, JOINTS_DIR, "Mean.npy", "Std.npy", MANIFEST,
                 *(f"{split}.txt" for split in (*SPLITS, "train_val", "all"))}  # fmt: skip
# how a build by another builder is trained on (its data config names no builder)
TRAIN_ON = {"prepare": "data=humanml3d (data=kit for a kit21 build)"}


def _refuse_foreign_directory(data_dir: Path, builder: str) -> None:
    """Raise if `data_dir` is not a directory this build may replace: one holding files that no
    builder wrote (someone's data), another builder's build (a prepared dataset met by
    data=demo, say), or a build with files added since (a rebuild replaces it whole, so they
    would be lost)."""
    manifest = read_manifest(data_dir) if data_dir.is_dir() else None
    if manifest is not None and manifest.get("builder") != builder:
        other = manifest.get("builder")
        hint = f"to train on it, give {TRAIN_ON[other]}" if other in TRAIN_ON else "choose another directory"
        raise FileExistsError(
            f"{data_dir} holds the {other} builder's data (its {MANIFEST}), not the {builder} builder's: "
            f"it is left alone; {hint}"
        )
    if manifest is not None:
        added = sorted(
            p.name for p in data_dir.iterdir() if p.name not in BUILT_ENTRIES and p.suffix != ".json"
        )
        if added:
            raise FileExistsError(
                f"{data_dir} holds files its build did not write ({', '.join(added[:5])}"
                f"{' ...' if len(added) > 5 else ''}): a rebuild replaces the directory whole, so they would "
                "be lost; it is left alone: move them out first, or build into another directory"
            )
    if data_dir.is_dir() and manifest is None and any(data_dir.iterdir()):
        raise FileExistsError(
            f"{data_dir} exists, is not empty and has no {MANIFEST}: it was not written by a dataset "
            "builder, so it is left alone. If it is your data in HumanML3D's layout, name its kind "
            "(data=humanml3d or data=kit); else point data.data_dir at an empty or new directory, or "
            "remove this one to have it built."
        )


def _why_building(data_dir: Path) -> str:
    """Why a build runs: for the log line that says where the data goes."""
    if not data_dir.exists():
        return "first use"
    if read_manifest(data_dir) is None:
        return "the directory is empty"
    return "its source data, parameters or builder code changed, or files are missing"


def _remove_leftovers(data_dir: Path) -> None:
    """Remove staging and retired directories of earlier builds that were killed (lock held)."""
    for prefix in (f".{data_dir.name}.tmp-", f".{data_dir.name}.old-"):
        for path in data_dir.parent.glob(f"{prefix}*"):
            if len(path.name) == len(prefix) + _MKDTEMP_RANDOM_CHARS and path.is_dir():
                shutil.rmtree(path, ignore_errors=True)


def _swap_in(staging: Path, data_dir: Path) -> None:
    """Rename `staging` to `data_dir`, retiring a previous `data_dir` first."""
    if not data_dir.exists():
        os.rename(staging, data_dir)
        return
    retired = Path(tempfile.mkdtemp(prefix=f".{data_dir.name}.old-", dir=data_dir.parent))
    os.rename(data_dir, retired / data_dir.name)
    try:
        os.rename(staging, data_dir)
    except BaseException:
        os.rename(retired / data_dir.name, data_dir)
        raise
    finally:
        shutil.rmtree(retired, ignore_errors=True)


# ----------------------------------------------------------------------------- writing


def write_motion_set(out_dir: Path, motions: MotionSet) -> dict[str, Any]:
    """Write `motions` into `out_dir` in the HumanML3D layout (no manifest) and summarise it.

    Motions of equal length go through the feature pipeline together (it takes leading batch
    dims), at most BATCH_MOTIONS at a time. Returns {"motions", "frames" (feature frames),
    "seconds", "splits": {split: count}, "feature_dim"}, and "extra_files" (their names) when
    there are any.
    """
    features: dict[str, np.ndarray] = {}
    skeleton = motions.skeleton
    for group in _group_by_length(motions.joints).values():
        for names in (group[i : i + BATCH_MOTIONS] for i in range(0, len(group), BATCH_MOTIONS)):
            joints = np.stack([np.asarray(motions.joints[n], dtype=np.float64) for n in names])
            batch_features = np.asarray(joints_to_features(joints, skeleton), dtype=np.float32)
            normalised = np.asarray(normalize_motion_positions(joints, skeleton), dtype=np.float32)[:, :-1]
            for name, motion_features, motion_joints in zip(names, batch_features, normalised, strict=True):
                save_npy_atomic(out_dir / FEATURES_DIR / f"{name}.npy", motion_features)
                save_npy_atomic(out_dir / JOINTS_DIR / f"{name}.npy", motion_joints)
                features[name] = motion_features
    mean, std = compute_mean_std(features[n] for n in motions.splits["train"])
    save_npy_atomic(out_dir / "Mean.npy", mean)
    save_npy_atomic(out_dir / "Std.npy", std)
    lists = {split: list(motions.splits[split]) for split in SPLITS}
    lists["train_val"] = lists["train"] + lists["val"]
    lists["all"] = lists["train_val"] + lists["test"]
    for split, names in lists.items():
        save_text_atomic(out_dir / f"{split}.txt", "".join(f"{n}\n" for n in names))
    for name, content in motions.extra_files.items():
        save_json_atomic(out_dir / name, content)
    frames = sum(len(f) for f in features.values())
    summary = {
        "motions": len(features),
        "frames": frames,
        "seconds": frames / motions.fps,
        "splits": {split: len(motions.splits[split]) for split in SPLITS},
        "feature_dim": int(mean.shape[0]),
    }
    if motions.extra_files:
        summary["extra_files"] = sorted(motions.extra_files)
    return summary


def _group_by_length(joints: Mapping[str, np.ndarray]) -> dict[int, list[str]]:
    groups: dict[int, list[str]] = {}
    for name, motion in joints.items():
        groups.setdefault(len(motion), []).append(name)
    return groups


def _read_names(path: Path) -> list[str]:
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]
