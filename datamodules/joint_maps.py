"""Joint maps: a rig's joints (a BVH hierarchy, or named joint arrays) onto the 22 SMPL joints.

A map gives each SMPL-22 joint (`motion_rvq.features.SMPL22_SKELETON.joint_names`) a point of
the rig: one of its joints, or a point between two of them, which is how the joints a rig lacks
are filled (a third spine joint, the collars), as the demo builder places SMPL joints at points
of its source joints (`datamodules.deepmimic`). The presets, for the rigs' usual joint names:

- `smpl`: joints named as the SMPL-22 joints (`left_hip`, or `L_Hip` as SMPL exports write it);
- `lafan1`: LAFAN1 (Ubisoft), 100STYLE and other Hips/Spine/Spine1/Spine2/LeftUpLeg/LeftToe rigs;
- `mixamo`: Mixamo exports, with or without the `mixamorig:` prefix (toes `LeftToeBase`);
- `cmu`: the CMU BVH conversions (LHipJoint, LowerBack, Spine, Spine1, Neck1, LeftToeBase):
  their spine has two joints below the neck, so SMPL's spine2 lies halfway between them, and
  their collars coincide with the top of the spine, so SMPL's collars lie halfway from there
  to the shoulders.

`auto` tries them in that order and takes the first whose joints the rig has. A user's map is a
YAML file of `smpl_joint: rig_joint` or `smpl_joint: {between: [rig_a, rig_b], at: 0.5}`
entries (`at` from rig_a, 0, to rig_b, 1). Rig joint names match exactly or, failing that,
ignoring case, `_`, `-`, `.`, spaces and any namespace prefix up to a `:`.

`kit21_from_smpl22` takes the 22 SMPL joints on to KIT-ML's 21 (`--skeleton kit21`).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datamodules.npy import MotionDataError
from motion_rvq.features import KIT21_SKELETON, SMPL22_SKELETON

SMPL22_NAMES: tuple[str, ...] = SMPL22_SKELETON.joint_names
PRESET_ORDER = ("smpl", "lafan1", "mixamo", "cmu")


class JointMapError(MotionDataError):
    """A joint map that does not fit a rig, or a map file that cannot be used (one line)."""


@dataclass(frozen=True)
class Point:
    """A point of a rig: joint `a`, or (1 - at) * a + at * b when `b` is given."""

    a: str
    b: str | None = None
    at: float = 0.0

    def names(self) -> tuple[str, ...]:
        return (self.a,) if self.b is None else (self.a, self.b)

    def to_json(self, rename: Mapping[str, str] | None = None) -> str | dict:
        rename = rename or {}
        if self.b is None:
            return rename.get(self.a, self.a)
        return {"between": [rename.get(self.a, self.a), rename.get(self.b, self.b)], "at": self.at}

    def __str__(self) -> str:
        return self.a if self.b is None else f"between({self.a}, {self.b}, at={self.at:g})"


def _mid(a: str, b: str, at: float = 0.5) -> Point:
    return Point(a, b, at)


def _sided(left: Mapping[str, object], right_of: str = "Right", left_of: str = "Left") -> dict:
    """A preset's left-side entries and their mirrors (rig names with `left_of` -> `right_of`)."""

    def mirror(value: object) -> object:
        if isinstance(value, str):
            return value.replace(left_of, right_of, 1)
        if isinstance(value, Point):
            return Point(mirror(value.a), None if value.b is None else mirror(value.b), value.at)
        return tuple(mirror(v) for v in value)  # alternatives

    entries = dict(left)
    entries.update({k.replace("left_", "right_", 1): mirror(v) for k, v in left.items()})
    return entries


# Each SMPL joint -> alternatives, the first one whose rig joints all exist is taken.
_LAFAN1_LEFT = {
    "left_hip": "LeftUpLeg", "left_knee": "LeftLeg", "left_ankle": "LeftFoot", "left_foot": "LeftToe",
    "left_collar": "LeftShoulder", "left_shoulder": "LeftArm", "left_elbow": "LeftForeArm",
    "left_wrist": "LeftHand",
}  # fmt: skip
_SPINE = {"pelvis": "Hips", "spine1": "Spine", "spine2": "Spine1", "spine3": "Spine2", "neck": "Neck",
          "head": "Head"}  # fmt: skip
_CMU_LEFT = {
    "left_hip": "LeftUpLeg", "left_knee": "LeftLeg", "left_ankle": "LeftFoot", "left_foot": "LeftToeBase",
    "left_collar": _mid("Spine1", "LeftArm"), "left_shoulder": "LeftArm", "left_elbow": "LeftForeArm",
    "left_wrist": "LeftHand",
}  # fmt: skip
PRESETS: dict[str, dict[str, object]] = {
    "smpl": {n: (n, re.sub("^left_", "L_", re.sub("^right_", "R_", n))) for n in SMPL22_NAMES},
    "lafan1": {**_SPINE, **_sided(_LAFAN1_LEFT)},
    "mixamo": {**_SPINE, **_sided({**_LAFAN1_LEFT, "left_foot": "LeftToeBase"})},
    "cmu": {
        "pelvis": "Hips", "spine1": "Spine", "spine2": _mid("Spine", "Spine1"), "spine3": "Spine1",
        "neck": "Neck1", "head": "Head", **_sided(_CMU_LEFT),
    },
}  # fmt: skip


def _alternatives(value: object) -> tuple[Point, ...]:
    if isinstance(value, (str, Point)):
        value = (value,)
    return tuple(Point(v) if isinstance(v, str) else v for v in value)  # type: ignore[union-attr]


@dataclass(frozen=True)
class JointMap:
    """A named map: SMPL joint -> alternatives (the first that fits a rig is used)."""

    name: str
    entries: Mapping[str, tuple[Point, ...]]

    def resolve(self, rig_names: Sequence[str], source: str) -> ResolvedMap:
        """This map on a rig with joints `rig_names`; JointMapError naming the first SMPL joint
        it cannot place, `source` and the rig's joints."""
        lookup = _NameLookup(rig_names)
        points, indices = [], []
        for smpl in SMPL22_NAMES:
            options = self.entries.get(smpl, ())
            found = next((p for p in options if all(lookup.find(n) is not None for n in p.names())), None)
            if found is None:
                tried = " or ".join(str(p) for p in options) or "no entry"
                raise JointMapError(
                    f"{source}: joint map {self.name!r} has no joint for SMPL joint {smpl!r} (tried: {tried}); "
                    f"the rig's joints: {', '.join(rig_names)}"
                )
            a = lookup.find(found.a)
            b = a if found.b is None else lookup.find(found.b)
            points.append(Point(rig_names[a], None if found.b is None else rig_names[b], found.at))
            indices.append((a, b, found.at))
        a, b, at = (np.asarray(column) for column in zip(*indices, strict=True))
        return ResolvedMap(self.name, tuple(points), a.astype(int), b.astype(int), at.astype(np.float64))

    def missing(self, rig_names: Sequence[str]) -> list[str]:
        """The SMPL joints this map cannot place on the rig."""
        lookup = _NameLookup(rig_names)
        return [
            smpl
            for smpl in SMPL22_NAMES
            if not any(all(lookup.find(n) is not None for n in p.names()) for p in self.entries.get(smpl, ()))
        ]


@dataclass(frozen=True)
class ResolvedMap:
    """A map on one rig: SMPL joint j = (1 - at[j]) * rig[a[j]] + at[j] * rig[b[j]]."""

    name: str
    points: tuple[Point, ...]
    a: np.ndarray
    b: np.ndarray
    at: np.ndarray

    def apply(self, positions: np.ndarray) -> np.ndarray:
        """(..., J_rig, 3) -> (..., 22, 3)."""
        w = self.at[:, None]
        return (1.0 - w) * positions[..., self.a, :] + w * positions[..., self.b, :]

    def to_json(self) -> dict:
        """{"preset" or "file": name, "joints": {smpl joint: rig joint or {between, at}}}."""
        joints = {smpl: p.to_json() for smpl, p in zip(SMPL22_NAMES, self.points, strict=True)}
        return {"map": self.name, "joints": joints}


class _NameLookup:
    """Rig joint names matched exactly, else by `normal_name` when that is unambiguous."""

    def __init__(self, names: Sequence[str]) -> None:
        self.exact = {n: i for i, n in reversed(list(enumerate(names)))}
        normal: dict[str, list[int]] = {}
        for i, n in enumerate(names):
            normal.setdefault(normal_name(n), []).append(i)
        self.normal = {k: v[0] for k, v in normal.items() if len(v) == 1}

    def find(self, name: str) -> int | None:
        found = self.exact.get(name)
        return found if found is not None else self.normal.get(normal_name(name))


def normal_name(name: str) -> str:
    """`mixamorig:Left_Up-Leg` -> `leftupleg`: no namespace, case, `_`, `-`, `.` or spaces."""
    return re.sub(r"[\s_.\-]", "", name.rpartition(":")[2]).lower()


def preset(name: str) -> JointMap:
    if name not in PRESETS:
        raise JointMapError(f"joint map {name!r}: expected one of auto, {', '.join(PRESETS)} or a YAML file")
    return JointMap(name, {k: _alternatives(v) for k, v in PRESETS[name].items()})


def auto_map(rig_names: Sequence[str], source: str) -> ResolvedMap:
    """The first preset (PRESET_ORDER) that fits the rig; else one line naming the closest preset's
    first missing SMPL joint and the rig's joints."""
    missing = {}
    for name in PRESET_ORDER:
        missing[name] = preset(name).missing(rig_names)
        if not missing[name]:
            return preset(name).resolve(rig_names, source)
    closest = min(PRESET_ORDER, key=lambda n: len(missing[n]))
    raise JointMapError(
        f"{source}: no joint-map preset fits this rig; the closest, {closest!r}, has no joint for SMPL joint "
        f"{missing[closest][0]!r} (missing {len(missing[closest])} of 22); the rig's joints: "
        f"{', '.join(rig_names)}; expected a rig of one of the presets {', '.join(PRESET_ORDER)} "
        "or --joint-map map.yaml"
    )


def resolve(joint_map: JointMap | None, rig_names: Sequence[str], source: str) -> ResolvedMap:
    """`joint_map` (None: auto) on one rig."""
    return auto_map(rig_names, source) if joint_map is None else joint_map.resolve(rig_names, source)


def load_joint_map(spec: str) -> JointMap | None:
    """--joint-map: "auto" (None), a preset name, or a YAML file of SMPL joint -> rig point."""
    if spec == "auto":
        return None
    if spec in PRESETS:
        return preset(spec)
    path = Path(spec)
    if not path.is_file():
        raise JointMapError(
            f"--joint-map {spec}: expected auto, one of the presets {', '.join(PRESETS)}, or a YAML file "
            "(no such file)"
        )
    return parse_joint_map(path.read_text(), os.fspath(path))


def parse_joint_map(text: str, source: str) -> JointMap:
    """A map from YAML text; JointMapError naming `source` and the entry when it is malformed."""
    import yaml  # installed with omegaconf

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f", line {mark.line + 1}" if mark is not None else ""
        raise JointMapError(f"{source}{where}: not YAML ({getattr(error, 'problem', error)})") from None
    if not isinstance(data, dict) or not data:
        raise JointMapError(
            f"{source}: expected a mapping of SMPL joint names to rig joints, got {data!r:.80}"
        )
    entries = {}
    for key, value in data.items():
        if key not in SMPL22_NAMES:
            raise JointMapError(
                f"{source}: {key!r} is not an SMPL-22 joint; expected one of {', '.join(SMPL22_NAMES)}"
            )
        entries[key] = (_parse_point(value, f"{source}: {key}"),)
    return JointMap(source, entries)


def _parse_point(value: object, where: str) -> Point:
    if isinstance(value, str) and value:
        return Point(value)
    if isinstance(value, dict) and set(value) <= {"between", "at"} and "between" in value:
        pair, at = value["between"], value.get("at", 0.5)
        if (
            isinstance(pair, list)
            and len(pair) == 2
            and all(isinstance(n, str) and n for n in pair)
            and isinstance(at, (int, float))
            and not isinstance(at, bool)
            and 0.0 <= at <= 1.0
        ):
            return Point(pair[0], pair[1], float(at))
    raise JointMapError(
        f"{where}: expected a rig joint name or {{between: [rig_a, rig_b], at: 0..1}}, got {value!r:.80}"
    )


def map_to_json(joint_map: JointMap | None) -> object:
    """A map's identity for a cache key: its name, or for a YAML map its entries."""
    if joint_map is None or joint_map.name in PRESETS:
        return "auto" if joint_map is None else joint_map.name
    return {k: [p.to_json() for p in v] for k, v in sorted(joint_map.entries.items())}


# ----------------------------------------------------------------------------- SMPL-22 -> KIT-21

# KIT-ML's 21 joints as points of the 22 SMPL joints. KIT's arms start at its neck joint and its
# feet have two joints beyond the ankle (metatarsal, toe) where SMPL has one (foot, the ball of
# the foot): the metatarsal is placed halfway from ankle to foot and the toe at SMPL's foot.
# The sides follow the project's names for KIT joints (skeleton.py), which match SMPL's facing.
KIT21_FROM_SMPL22: dict[str, Point] = {
    "root": Point("pelvis"), "torso_low": Point("spine1"), "torso_high": Point("spine3"),
    "neck": Point("neck"), "head": Point("head"),
    **{f"{s}_{j}": Point(f"{s}_{j}") for s in ("right", "left") for j in ("shoulder", "elbow", "wrist")},
    **{f"{s}_{j}": Point(f"{s}_{j}") for s in ("right", "left") for j in ("hip", "knee")},
    **{f"{s}_ankle": Point(f"{s}_ankle") for s in ("right", "left")},
    **{f"{s}_metatarsal": Point(f"{s}_ankle", f"{s}_foot", 0.5) for s in ("right", "left")},
    **{f"{s}_toe": Point(f"{s}_foot") for s in ("right", "left")},
}  # fmt: skip


def kit21_from_smpl22(joints: np.ndarray) -> np.ndarray:
    """(..., 22, 3) SMPL-22 joints -> (..., 21, 3) KIT-21 joints, same units."""
    index = {n: i for i, n in enumerate(SMPL22_NAMES)}
    points = [KIT21_FROM_SMPL22[n] for n in KIT21_SKELETON.joint_names]
    a = np.array([index[p.a] for p in points])
    b = np.array([index[p.b if p.b is not None else p.a] for p in points])
    w = np.array([p.at for p in points])[:, None]
    return (1.0 - w) * joints[..., a, :] + w * joints[..., b, :]
