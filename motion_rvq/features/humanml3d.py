"""HumanML3D motion features: joint positions to the 263-dim (or KIT's 251-dim) vectors and back.

`joints_to_features` follows the dataset's own pipeline step by step, quirks included, so that
features computed here from the dataset's joints match its `new_joint_vecs/` files:

1. optionally retarget to a reference skeleton's bone lengths (`retarget_joints`);
2-4. put the motion on the floor, its first root xz at the origin, facing +Z at frame 0
   (`normalize_motion_positions`; these are the "global positions");
5. foot contacts: squared per-frame displacement below a threshold (`foot_contacts`);
6-7. inverse kinematics with the smoothed heading r(t), r(0) = identity
   (`skeleton.inverse_kinematics`), made sign-continuous over time;
8-11. root yaw and xz velocity, root height, root-relative joints ("ric"), 6D local rotations,
   joint velocities, contacts, of frames 0..T-2.

`recover_joints` inverts the root and ric parts (the dataset's `recover_from_ric`), natively
for torch tensors too (differentiable, any leading dims), so training metrics can use it on GPU.
"""

from __future__ import annotations

import numpy as np

from motion_rvq.features._array import Array, is_torch, like, namespace, to_numpy
from motion_rvq.features.layout import FeatureLayout, layout_for_dim
from motion_rvq.features.quaternion import (
    make_continuous,
    normalize,
    qbetween,
    qinv,
    qmul,
    qrot,
    quat_to_rot6d,
    yaw_quat,
)
from motion_rvq.features.skeleton import (
    FORWARD,
    SKELETONS,
    Skeleton,
    across_direction,
    bone_lengths,
    forward_from_across,
    forward_kinematics,
    get_skeleton,
    inverse_kinematics,
    rest_offsets,
)

SkeletonLike = Skeleton | str

# ----------------------------------------------------------------------------- validation


def _validated_joints(joints: Array, skeleton: Skeleton, name: str, *, min_frames: int = 2) -> np.ndarray:
    """`joints` (..., T, J, 3) as float64 numpy, or a ValueError saying what is wrong with it."""
    shape = tuple(joints.shape) if hasattr(joints, "shape") else np.shape(joints)
    num_joints = skeleton.num_joints
    if len(shape) < 3 or shape[-1] != 3 or shape[-2] != num_joints:
        hint = ""
        if len(shape) >= 2 and shape[-2] != num_joints:
            others = [s.name for s in SKELETONS.values() if s.num_joints == shape[-2]]
            if others:
                hint = f"; for {shape[-2]}-joint motion pass skeleton={others[0]!r}"
        raise ValueError(
            f"{name}: expected shape (..., T, {num_joints}, 3) (T frames of {num_joints} joints, xyz) "
            f"for skeleton {skeleton.name!r}, got shape {shape}{hint}"
        )
    if shape[-3] < min_frames:
        raise ValueError(
            f"{name}: expected at least {min_frames} frames (T frames of joints give T - 1 feature frames), "
            f"got T={shape[-3]} in shape {shape}"
        )
    return _finite_float64(joints, name)


def _finite_float64(values: Array, name: str) -> np.ndarray:
    array = to_numpy(values).astype(np.float64)
    bad = ~np.isfinite(array)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}: {int(bad.sum())} of {array.size} values are NaN or infinite (first at index {first}); "
            "expected finite positions"
        )
    return array


def _reference_pose(reference: Array, skeleton: Skeleton) -> np.ndarray:
    """The (J, 3) pose whose bone lengths a retarget adopts: a pose, or a motion's frame 0."""
    shape = tuple(np.shape(reference)) if not is_torch(reference) else tuple(reference.shape)
    if len(shape) not in (2, 3) or shape[-2:] != (skeleton.num_joints, 3):
        raise ValueError(
            f"reference: expected a pose ({skeleton.num_joints}, 3) or a motion (T, {skeleton.num_joints}, 3) "
            f"for skeleton {skeleton.name!r}, got shape {shape}"
        )
    pose = _finite_float64(reference, "reference")
    return pose if pose.ndim == 2 else pose[0]


def _feature_layout(features: Array, skeleton: SkeletonLike | None) -> FeatureLayout:
    shape = tuple(features.shape)
    if len(shape) < 2 or shape[-2] < 1:
        raise ValueError(
            f"features: expected shape (..., T, D) with T >= 1 and D = 12 * J - 1 "
            f"(263 for SMPL-22, 251 for KIT-21), got shape {shape}"
        )
    if skeleton is not None:
        layout = get_skeleton(skeleton).layout
        if shape[-1] != layout.dim:
            raise ValueError(
                f"features: skeleton {get_skeleton(skeleton).name!r} has {layout.dim} feature dims, "
                f"got shape {shape}"
            )
        return layout
    try:
        return layout_for_dim(shape[-1])
    except ValueError as error:
        raise ValueError(f"features: shape {shape}: {error}") from None


def _as_float(x: Array) -> Array:
    """Floating-point `x` (integer arrays become float32), same kind of array."""
    if is_torch(x):
        return x if x.is_floating_point() else x.float()
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float32)


# ----------------------------------------------------------------------------- joints -> features


def retarget_joints(joints: Array, reference: Array, skeleton: SkeletonLike = "smpl22") -> Array:
    """Step 1: give a motion the bone lengths of a reference pose, keeping its bone directions.

    joints: (..., T, J, 3); reference: (J, 3) pose or (T', J, 3) motion (its frame 0 is used;
    HumanML3D used its motion 000021) -> (..., T, J, 3) float32, same kind as `joints`. The
    root trajectory is scaled by the ratio of the reference's leg length to the motion's.
    """
    skel = get_skeleton(skeleton)
    positions = _validated_joints(joints, skel, "joints", min_frames=1)
    retargeted = _retarget(positions, _reference_pose(reference, skel), skel)
    return like(retargeted.astype(np.float32), joints)


def _retarget(positions: np.ndarray, reference_pose: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    leg = list(skeleton.leg_bones)
    source_leg = bone_lengths(positions[..., 0, :, :], skeleton)[..., leg].sum(axis=-1)
    target_leg = bone_lengths(reference_pose, skeleton)[leg].sum()
    scale = target_leg / source_leg  # (...,)
    local = inverse_kinematics(positions, skeleton, smooth_forward=False)
    root = positions[..., 0, :] * scale[..., None, None]
    return forward_kinematics(local, root, rest_offsets(skeleton, reference_pose), skeleton)


def normalize_motion_positions(joints: Array, skeleton: SkeletonLike = "smpl22") -> Array:
    """Steps 2-4: on the floor, first root xz at the origin, facing +Z at frame 0.

    joints: (..., T, J, 3) metres, Y up -> (..., T, J, 3) float32, same kind as `joints`: the
    "global positions" the features describe; `recover_joints(joints_to_features(j))` gives
    back `normalize_motion_positions(j)[..., :-1, :, :]`.
    """
    skel = get_skeleton(skeleton)
    positions = _validated_joints(joints, skel, "joints", min_frames=1)
    return like(_normalize(positions, skel).astype(np.float32), joints)


def _normalize(positions: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    floor = positions[..., 1].min(axis=(-2, -1))  # (...,) over all frames and joints
    positions = positions - np.stack([0 * floor, floor, 0 * floor], axis=-1)[..., None, None, :]
    first_root_xz = positions[..., 0, 0, :] * np.array([1.0, 0.0, 1.0])
    positions = positions - first_root_xz[..., None, None, :]
    forward = normalize(
        forward_from_across(across_direction(positions[..., 0, :, :], skeleton, hip_sign=1.0))
    )
    face_z = qbetween(forward, np.asarray(FORWARD))  # (..., 4)
    return qrot(face_z[..., None, None, :], positions)


def foot_contacts(
    global_positions: np.ndarray, skeleton: SkeletonLike = "smpl22", threshold: float | None = None
) -> np.ndarray:
    """Step 5: 1.0 where a foot joint moves less than sqrt(threshold) to the next frame.

    global_positions: (..., T, J, 3) numpy -> (..., T-1, 4) float64, left pair then right pair;
    contact means |p(t+1) - p(t)|^2 < threshold (None: the skeleton's dataset value).
    """
    skel = get_skeleton(skeleton)
    threshold = skel.feet_threshold if threshold is None else threshold
    feet = [*skel.left_feet, *skel.right_feet]
    step = global_positions[..., 1:, feet, :] - global_positions[..., :-1, feet, :]
    return ((step**2).sum(axis=-1) < threshold).astype(np.float64)


def _root_yaw_velocity(heading: np.ndarray) -> np.ndarray:
    """arcsin of the y component of r(t+1) r(t)^-1: (..., T, 4) -> (..., T-1)."""
    turn = qmul(heading[..., 1:, :], qinv(heading[..., :-1, :]))
    return np.arcsin(np.clip(turn[..., 2], -1.0, 1.0))


def _root_relative_in_heading(global_positions: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Every joint minus the root's xz, rotated by r(t): (..., T, J, 3), (..., T, 4) -> (..., T, J, 3)."""
    root_xz = global_positions[..., :1, :] * np.array([1.0, 0.0, 1.0])
    return qrot(heading[..., None, :], global_positions - root_xz)


def _flatten_joints(x: np.ndarray) -> np.ndarray:
    """(..., J, c) -> (..., J * c)."""
    return x.reshape(*x.shape[:-2], -1)


def _features_from_global(
    global_positions: np.ndarray, skeleton: Skeleton, threshold: float | None
) -> np.ndarray:
    """Steps 5-11 on normalised positions: (..., T, J, 3) -> (..., T-1, 12J-1) float64."""
    layout = skeleton.layout
    local = inverse_kinematics(global_positions, skeleton, smooth_forward=True)
    heading = make_continuous(local[..., 0, :])  # r(t), (..., T, 4)
    root = global_positions[..., 0, :]
    root_step = root[..., 1:, :] - root[..., :-1, :]
    joint_step = global_positions[..., 1:, :, :] - global_positions[..., :-1, :, :]

    features = np.empty((*global_positions.shape[:-3], global_positions.shape[-3] - 1, layout.dim))
    features[..., layout.root_yaw_vel] = _root_yaw_velocity(heading)[..., None]
    features[..., layout.root_xz_vel] = qrot(heading[..., 1:, :], root_step)[..., [0, 2]]
    features[..., layout.root_height] = root[..., :-1, 1:2]
    features[..., layout.ric] = _flatten_joints(
        _root_relative_in_heading(global_positions, heading)[..., :-1, 1:, :]
    )
    features[..., layout.rot6d] = _flatten_joints(quat_to_rot6d(local[..., :-1, 1:, :]))
    features[..., layout.velocity] = _flatten_joints(qrot(heading[..., :-1, None, :], joint_step))
    features[..., layout.contacts] = foot_contacts(global_positions, skeleton, threshold)
    return features


def joints_to_features(
    joints: Array,
    skeleton: SkeletonLike = "smpl22",
    *,
    feet_threshold: float | None = None,
    reference: Array | None = None,
) -> Array:
    """HumanML3D features of a motion: (..., T, J, 3) metres, Y up -> (..., T-1, 12J-1) float32.

    263 dims for SMPL-22, 251 for KIT-21 (`skeleton="kit21"`); numpy in gives numpy out, a
    tensor gives a tensor on its device (computed through numpy, not differentiable).
    feet_threshold: squared displacement per frame below which a foot joint is in contact;
    None takes the skeleton's dataset value (0.002 for SMPL-22 in metres, 0.05 for KIT-ML in
    millimetres). reference: a pose (J, 3) or motion (T', J, 3) whose bone lengths the motion
    is retargeted to first (step 1); None keeps the motion's own.
    """
    skel = get_skeleton(skeleton)
    positions = _validated_joints(joints, skel, "joints")
    if reference is not None:
        positions = _retarget(positions, _reference_pose(reference, skel), skel)
    features = _features_from_global(_normalize(positions, skel), skel, feet_threshold)
    return like(features.astype(np.float32), joints)


# ----------------------------------------------------------------------------- features -> joints


def recover_root(features: Array) -> tuple[Array, Array]:
    """Root heading quaternions and root positions from the root features (dims 0..3).

    features: (..., T, D) -> heading (..., T, 4), a yaw (cos a, 0, sin a, 0) with a(0) = 0 and
    a(t) the sum of the yaw velocities of frames < t; root positions (..., T, 3), the xz
    velocities turned back by the heading and summed from the origin, y the stored height.
    numpy or torch (differentiable), same kind and dtype out.
    """
    features = _as_float(features)
    layout = _feature_layout(features, None)
    xp = namespace(features)
    yaw_velocity = features[..., layout.root_yaw_vel.start]  # (..., T)
    before = xp.concatenate([xp.zeros_like(yaw_velocity[..., :1]), yaw_velocity[..., :-1]], axis=-1)
    heading = yaw_quat(xp.cumsum(before, axis=-1))

    xz_velocity = features[..., :-1, layout.root_xz_vel]  # (..., T-1, 2) in the heading of t+1
    zero = xp.zeros_like(xz_velocity[..., :1])
    step = xp.concatenate([xz_velocity[..., :1], zero, xz_velocity[..., 1:]], axis=-1)
    step = xp.concatenate([xp.zeros_like(features[..., :1, :3]), step], axis=-2)  # (..., T, 3), none at t=0
    path = xp.cumsum(qrot(qinv(heading), step), axis=-2)
    root = xp.stack([path[..., 0], features[..., layout.root_height.start], path[..., 2]], axis=-1)
    return heading, root


def recover_joints(features: Array, skeleton: SkeletonLike | None = None) -> Array:
    """Joint positions from HumanML3D features (the dataset's `recover_from_ric`).

    features: (..., T, D) -> (..., T, J, 3), J from `skeleton` or inferred from D (263 ->
    22, 251 -> 21). Only the root and ric dims are read. numpy in gives numpy out; torch in
    gives torch out, computed natively (same device and dtype, differentiable).
    """
    features = _as_float(features)
    layout = _feature_layout(features, skeleton)
    xp = namespace(features)
    heading, root = recover_root(features)
    ric = features[..., layout.ric].reshape((*features.shape[:-1], layout.num_joints - 1, 3))
    root_xz = xp.stack([root[..., 0], xp.zeros_like(root[..., 0]), root[..., 2]], axis=-1)
    joints = qrot(qinv(heading)[..., None, :], ric) + root_xz[..., None, :]
    return xp.concatenate([root[..., None, :], joints], axis=-2)


# ----------------------------------------------------------------------------- augmentation


def mirror_joints(joints: Array, skeleton: SkeletonLike = "smpl22") -> Array:
    """The left-right mirror of a motion: x negated and left/right joints swapped.

    joints: (..., J, 3) -> (..., J, 3), same kind and dtype (HumanML3D's `M<name>` copies).
    """
    skel = get_skeleton(skeleton)
    joints = joints if is_torch(joints) else np.asarray(joints)
    shape = tuple(joints.shape)
    if len(shape) < 2 or shape[-2:] != (skel.num_joints, 3):
        raise ValueError(
            f"joints: expected shape (..., {skel.num_joints}, 3) for skeleton {skel.name!r}, got shape {shape}"
        )
    xp = namespace(joints)
    swapped = joints[..., list(skel.mirror_permutation), :]
    return xp.stack([-swapped[..., 0], swapped[..., 1], swapped[..., 2]], axis=-1)
