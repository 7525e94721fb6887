"""Skeletons (SMPL-22 for HumanML3D, 21 joints for KIT-ML), forward and inverse kinematics.

A `Skeleton` holds what the HumanML3D feature pipeline needs to know about a body: the
kinematic chains, the rest-pose bone directions the inverse kinematics measures rotations
from, the foot joints of the contact features, the hips and shoulders that define facing, the
two leg bones whose lengths scale the root when retargeting, and the left/right joint pairs
that a mirror swaps.

Conventions are HumanML3D's: positions (..., T, J, 3), Y up; local rotations (..., T, J, 4)
quaternions (w, x, y, z) where entry 0 is the root's heading and entry j > 0 the rotation of
the bone that ends at joint j, relative to the rotation accumulated along its chain, and every
chain starts from the root's heading (also the arm chains that start at the spine).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from motion_rvq.features._array import Array, namespace
from motion_rvq.features.filters import gaussian_filter1d
from motion_rvq.features.layout import FeatureLayout
from motion_rvq.features.quaternion import normalize, qbetween, qinv, qmul, qrot

UP = (0.0, 1.0, 0.0)
FORWARD = (0.0, 0.0, 1.0)
FACING_SMOOTHING_SIGMA = 20.0  # frames; HumanML3D uses this for both datasets


@dataclass(frozen=True)
class FacingJoints:
    """The joints whose left-to-right vectors define which way a body faces."""

    right_hip: int
    left_hip: int
    right_shoulder: int
    left_shoulder: int


@dataclass(frozen=True)
class Skeleton:
    """A body's joints and the facts about them that the HumanML3D features use.

    rest_directions: (J, 3) unit direction of each bone from its parent in the rest pose
    (joint 0, the root, has none: zeros). left_feet / right_feet: the two joints of each foot
    whose contacts are features, left pair first in the feature vector. leg_bones: the two
    joints whose bone lengths sum to the leg length used when retargeting. feet_threshold: the
    dataset's squared per-frame displacement below which a foot joint is in contact.
    mm_per_unit: millimetres per unit of the dataset's positions (1000: metres; 1: millimetres).
    """

    name: str
    joint_names: tuple[str, ...]
    kinematic_chains: tuple[tuple[int, ...], ...]
    rest_directions: tuple[tuple[float, float, float], ...]
    left_feet: tuple[int, int]
    right_feet: tuple[int, int]
    facing: FacingJoints
    leg_bones: tuple[int, int]
    mirror_pairs: tuple[tuple[int, int], ...]
    feet_threshold: float
    mm_per_unit: float

    def __post_init__(self) -> None:
        num_joints = len(self.joint_names)
        if len(self.rest_directions) != num_joints:
            raise ValueError(
                f"skeleton {self.name!r}: {len(self.rest_directions)} rest directions for {num_joints} joints"
            )
        children = sorted(j for chain in self.kinematic_chains for j in chain[1:])
        if children != list(range(1, num_joints)):
            raise ValueError(
                f"skeleton {self.name!r}: the kinematic chains must reach every joint 1..{num_joints - 1} "
                f"exactly once (as a non-first chain element), got {children}"
            )
        reached = {0}
        for chain in self.kinematic_chains:
            if chain[0] not in reached:
                raise ValueError(
                    f"skeleton {self.name!r}: chain {chain} starts at joint {chain[0]}, which no earlier chain reaches"
                )
            reached.update(chain)
        mirrored = sorted(j for pair in self.mirror_pairs for j in pair)
        if len(set(mirrored)) != len(mirrored) or not all(0 < j < num_joints for j in mirrored):
            raise ValueError(
                f"skeleton {self.name!r}: mirror_pairs {self.mirror_pairs} must be disjoint joints"
            )

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def layout(self) -> FeatureLayout:
        """Where each feature group lies in this skeleton's feature vector."""
        return FeatureLayout(self.num_joints)

    @cached_property
    def parents(self) -> tuple[int, ...]:
        """The parent of every joint; -1 for the root."""
        parents = [-1] * self.num_joints
        for chain in self.kinematic_chains:
            for parent, child in itertools.pairwise(chain):
                parents[child] = parent
        return tuple(parents)

    @cached_property
    def mirror_permutation(self) -> tuple[int, ...]:
        """Joint order of the mirrored body: joint i of a mirror is joint perm[i] of the original."""
        perm = list(range(self.num_joints))
        for a, b in self.mirror_pairs:
            perm[a], perm[b] = b, a
        return tuple(perm)

    def rest_directions_array(self) -> np.ndarray:
        """(J, 3) float64."""
        return np.asarray(self.rest_directions, dtype=np.float64)

    def __repr__(self) -> str:
        return f"Skeleton({self.name!r}, {self.num_joints} joints)"


# fmt: off
_SMPL22_JOINTS = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist",
)
_SMPL22_REST_DIRECTIONS = (
    (0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, -1, 0), (0, 1, 0), (0, -1, 0),
    (0, -1, 0), (0, 1, 0), (0, 0, 1), (0, 0, 1), (0, 1, 0), (1, 0, 0), (-1, 0, 0), (0, 0, 1),
    (0, -1, 0), (0, -1, 0), (0, -1, 0), (0, -1, 0), (0, -1, 0), (0, -1, 0),
)
# Sides are named as HumanML3D's code names them (its chain 0, 11..15 is the "right" leg).
_KIT21_JOINTS = (
    "root", "torso_low", "torso_high", "neck", "head", "right_shoulder", "right_elbow",
    "right_wrist", "left_shoulder", "left_elbow", "left_wrist", "right_hip", "right_knee",
    "right_ankle", "right_metatarsal", "right_toe", "left_hip", "left_knee", "left_ankle",
    "left_metatarsal", "left_toe",
)
_KIT21_REST_DIRECTIONS = (
    (0, 0, 0), (0, 1, 0), (0, 1, 0), (0, 1, 0), (0, 1, 0), (1, 0, 0), (0, -1, 0), (0, -1, 0),
    (-1, 0, 0), (0, -1, 0), (0, -1, 0), (1, 0, 0), (0, -1, 0), (0, -1, 0), (0, 0, 1), (0, 0, 1),
    (-1, 0, 0), (0, -1, 0), (0, -1, 0), (0, 0, 1), (0, 0, 1),
)
# fmt: on

SMPL22_SKELETON = Skeleton(
    name="smpl22",
    joint_names=_SMPL22_JOINTS,
    kinematic_chains=(
        (0, 2, 5, 8, 11),
        (0, 1, 4, 7, 10),
        (0, 3, 6, 9, 12, 15),
        (9, 14, 17, 19, 21),
        (9, 13, 16, 18, 20),
    ),
    rest_directions=_SMPL22_REST_DIRECTIONS,
    left_feet=(7, 10),
    right_feet=(8, 11),
    facing=FacingJoints(right_hip=2, left_hip=1, right_shoulder=17, left_shoulder=16),
    leg_bones=(5, 8),
    mirror_pairs=((1, 2), (4, 5), (7, 8), (10, 11), (13, 14), (16, 17), (18, 19), (20, 21)),
    feet_threshold=0.002,
    mm_per_unit=1000.0,  # HumanML3D positions are in metres
)

KIT21_SKELETON = Skeleton(
    name="kit21",
    joint_names=_KIT21_JOINTS,
    kinematic_chains=(
        (0, 11, 12, 13, 14, 15),
        (0, 16, 17, 18, 19, 20),
        (0, 1, 2, 3, 4),
        (3, 5, 6, 7),
        (3, 8, 9, 10),
    ),
    rest_directions=_KIT21_REST_DIRECTIONS,
    left_feet=(19, 20),
    right_feet=(14, 15),
    facing=FacingJoints(right_hip=11, left_hip=16, right_shoulder=5, left_shoulder=8),
    leg_bones=(17, 18),
    mirror_pairs=((5, 8), (6, 9), (7, 10), (11, 16), (12, 17), (13, 18), (14, 19), (15, 20)),
    feet_threshold=0.05,  # KIT-ML positions are in millimetres
    mm_per_unit=1.0,
)

SKELETONS: dict[str, Skeleton] = {s.name: s for s in (SMPL22_SKELETON, KIT21_SKELETON)}


def get_skeleton(skeleton: Skeleton | str) -> Skeleton:
    """A `Skeleton` from itself or its name ("smpl22" for HumanML3D, "kit21" for KIT-ML)."""
    if isinstance(skeleton, Skeleton):
        return skeleton
    if skeleton in SKELETONS:
        return SKELETONS[skeleton]
    raise ValueError(f"skeleton={skeleton!r}: expected a Skeleton or one of {sorted(SKELETONS)}")


def bone_lengths(joints: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Length of the bone ending at each joint (0 for the root): (..., J, 3) -> (..., J)."""
    parents = np.asarray(skeleton.parents)
    bones = joints[..., 1:, :] - joints[..., parents[1:], :]
    lengths = np.sqrt((bones**2).sum(axis=-1))
    return np.concatenate([np.zeros_like(lengths[..., :1]), lengths], axis=-1)


def rest_offsets(skeleton: Skeleton, pose: np.ndarray) -> np.ndarray:
    """The rest-pose bone offsets with the bone lengths of `pose`: (J, 3) -> (J, 3).

    Offset j is the rest direction of bone j scaled by its length in `pose`, as HumanML3D's
    `get_offsets_joints` does.
    """
    return (
        skeleton.rest_directions_array() * bone_lengths(np.asarray(pose, dtype=np.float64), skeleton)[:, None]
    )


def across_direction(joints: np.ndarray, skeleton: Skeleton, *, hip_sign: float = 1.0) -> np.ndarray:
    """Unit left-to-right body vector: (..., J, 3) -> (..., 3).

    hip_sign * (right_hip - left_hip) + (right_shoulder - left_shoulder), normalised. HumanML3D's
    inverse kinematics uses hip_sign = -1 (the shoulders, being wider, still dominate).
    """
    f = skeleton.facing
    hips = joints[..., f.right_hip, :] - joints[..., f.left_hip, :]
    shoulders = joints[..., f.right_shoulder, :] - joints[..., f.left_shoulder, :]
    return normalize(hip_sign * hips + shoulders)


def forward_from_across(across: np.ndarray) -> np.ndarray:
    """The horizontal forward direction up x across (not normalised): (..., 3) -> (..., 3)."""
    up = np.broadcast_to(np.asarray(UP), across.shape)
    return np.cross(up, across)


def heading_quaternions(joints: np.ndarray, skeleton: Skeleton, *, smooth: bool = True) -> np.ndarray:
    """HumanML3D's per-frame heading r(t), the yaw that turns the body's forward onto +Z.

    joints: (..., T, J, 3) -> (..., T, 4). Forward is up x across with the inverse-kinematics
    hip sign (-1), Gaussian-smoothed over time (sigma 20 frames, edges held) when `smooth`,
    then normalised. r(0) is the identity, whatever the first frame faces.
    """
    forward = forward_from_across(across_direction(joints, skeleton, hip_sign=-1.0))
    if smooth:
        forward = gaussian_filter1d(forward, FACING_SMOOTHING_SIGMA, axis=-2)
    heading = qbetween(normalize(forward), np.asarray(FORWARD))
    heading[..., 0, :] = (1.0, 0.0, 0.0, 0.0)
    return heading


def inverse_kinematics(joints: np.ndarray, skeleton: Skeleton, *, smooth_forward: bool = True) -> np.ndarray:
    """Local rotations that take the rest directions onto the bones of `joints`.

    joints: (..., T, J, 3) -> (..., T, J, 4) float64. Entry 0 is the heading r(t) (see
    `heading_quaternions`). Along each chain, starting from r(t), the rotation of bone j is
    R_parent^-1 between(rest direction j, unit bone j), and R accumulates it.
    """
    joints = np.asarray(joints, dtype=np.float64)
    heading = heading_quaternions(joints, skeleton, smooth=smooth_forward)
    rest = skeleton.rest_directions_array()
    local = np.zeros((*joints.shape[:-1], 4))
    local[..., 0, :] = heading
    for chain in skeleton.kinematic_chains:
        accumulated = heading
        for parent, child in itertools.pairwise(chain):
            bone = normalize(joints[..., child, :] - joints[..., parent, :])
            rotation = qmul(qinv(accumulated), qbetween(rest[child], bone))
            local[..., child, :] = rotation
            accumulated = qmul(accumulated, rotation)
    return local


def forward_kinematics(
    local_rotations: Array, root_positions: Array, offsets: Array, skeleton: Skeleton
) -> Array:
    """Joint positions from local rotations, root positions and rest offsets (numpy or torch).

    local_rotations: (..., T, J, 4) as returned by `inverse_kinematics`; root_positions:
    (..., T, 3); offsets: (J, 3) rest-pose bone offsets (`rest_offsets`) -> (..., T, J, 3).
    Joint j = joint parent(j) + R_j offset_j, with R_j accumulated along the chain from entry 0.
    """
    xp = namespace(local_rotations)
    positions: list[Array | None] = [None] * skeleton.num_joints
    positions[0] = root_positions
    for chain in skeleton.kinematic_chains:
        accumulated = local_rotations[..., 0, :]
        for parent, child in itertools.pairwise(chain):
            accumulated = qmul(accumulated, local_rotations[..., child, :])
            positions[child] = positions[parent] + qrot(accumulated, offsets[child])
    return xp.stack(positions, axis=-2)
