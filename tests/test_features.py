"""HumanML3D features: joints -> features -> joints, the pipeline's quirks, skeletons, quaternions.

The motions are procedural: a T-pose with plausible bone lengths, driven by smoothly varying
random joint rotations, walking along a path that turns one and a half times (so the heading
passes through facing -Z, where the quaternion sign handling matters).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from motion_rvq.features import (
    KIT21_LAYOUT,
    KIT21_SKELETON,
    SMPL22_LAYOUT,
    SMPL22_SKELETON,
    Skeleton,
    forward_kinematics,
    inverse_kinematics,
    joints_to_features,
    mirror_joints,
    normalize_motion_positions,
    recover_joints,
    recover_root,
    retarget_joints,
)
from motion_rvq.features.filters import gaussian_filter1d, gaussian_kernel1d
from motion_rvq.features.quaternion import (
    make_continuous,
    matrix_to_quat,
    matrix_to_rot6d,
    qbetween,
    qinv,
    qmul,
    qrot,
    quat_to_matrix,
    quat_to_rot6d,
    rot6d_to_matrix,
)
from motion_rvq.features.skeleton import bone_lengths, rest_offsets

# ----------------------------------------------------------------------------- procedural motion

# T-pose bone offsets from the parent, metres, facing +Z (the body's left is +X).
SMPL_OFFSETS = np.array([
    [0.0, 0.93, 0.0], [0.06, -0.09, 0.0], [-0.06, -0.09, 0.0], [0.0, 0.11, -0.01], [0.04, -0.38, 0.0],
    [-0.04, -0.38, 0.0], [0.0, 0.135, 0.01], [-0.01, -0.40, -0.04], [0.01, -0.40, -0.04], [0.0, 0.055, 0.0],
    [0.02, -0.06, 0.12], [-0.02, -0.06, 0.12], [0.0, 0.21, -0.03], [0.08, 0.12, -0.01], [-0.08, 0.12, -0.01],
    [0.0, 0.09, 0.05], [0.12, 0.04, -0.02], [-0.12, 0.04, -0.02], [0.26, 0.0, -0.02], [-0.26, 0.0, -0.02],
    [0.25, 0.01, 0.0], [-0.25, 0.01, 0.0],
])  # fmt: skip
# KIT-ML: the chains HumanML3D calls "right" (11..15, 5..7) on the body's right, -X.
KIT_OFFSETS = np.array([
    [0.0, 1.0, 0.0], [0.0, 0.10, 0.0], [0.0, 0.18, 0.0], [0.0, 0.25, 0.0], [0.0, 0.15, 0.02],
    [-0.18, -0.03, 0.0], [-0.02, -0.28, 0.0], [0.0, -0.25, 0.02], [0.18, -0.03, 0.0], [0.02, -0.28, 0.0],
    [0.0, -0.25, 0.02], [-0.09, -0.06, 0.0], [0.0, -0.42, 0.01], [0.0, -0.41, -0.03], [0.0, -0.06, 0.10],
    [0.0, -0.01, 0.06], [0.09, -0.06, 0.0], [0.0, -0.42, 0.01], [0.0, -0.41, -0.03], [0.0, -0.06, 0.10],
    [0.0, -0.01, 0.06],
])  # fmt: skip


def axis_angle_to_matrix(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: (..., 3) -> (..., 3, 3)."""
    angle = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    axis = axis_angle / np.maximum(angle, 1e-12)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(*x.shape, 3, 3)
    s, c = np.sin(angle)[..., None], np.cos(angle)[..., None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def yaw_matrix(angle: np.ndarray) -> np.ndarray:
    """Rotation about +Y: (...) -> (..., 3, 3)."""
    return axis_angle_to_matrix(np.stack([0 * angle, angle, 0 * angle], axis=-1))


def make_motion(
    offsets: np.ndarray,
    skeleton: Skeleton,
    *,
    seed: int,
    frames: int = 120,
    initial_yaw: float = 0.0,
    turn: float = 3 * np.pi,
    scale: float = 1.0,
    start: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """A rigid skeleton walking (1.2 m/s, 20 fps) and turning, limbs swinging: (frames, J, 3)."""
    rng = np.random.default_rng(seed)
    num_joints = len(offsets)
    t = np.arange(frames) / 20.0
    amplitude = rng.uniform(0.05, 0.35, size=(2, num_joints, 3))
    amplitude[:, 0] *= 0.3  # the pelvis only wobbles
    frequency = rng.uniform(0.3, 1.5, size=(2, num_joints, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(2, num_joints, 3))
    swing = (
        amplitude[:, None] * np.sin(2 * np.pi * frequency[:, None] * t[None, :, None, None] + phase[:, None])
    ).sum(0)
    local = axis_angle_to_matrix(swing)  # (T, J, 3, 3)

    yaw = initial_yaw + turn * t / t[-1]
    heading = np.stack([np.sin(yaw), 0 * yaw, np.cos(yaw)], axis=-1)
    root = np.cumsum(1.2 / 20.0 * heading, axis=0) + np.array([start[0], 0.0, start[1]])
    root[:, 1] = offsets[0, 1] * scale + 0.03 * np.sin(2 * np.pi * 2 * t)

    rotations = [yaw_matrix(yaw) @ local[:, 0]] + [None] * (num_joints - 1)
    positions = [root] + [None] * (num_joints - 1)
    for joint in range(1, num_joints):
        parent = skeleton.parents[joint]
        rotations[joint] = rotations[parent] @ local[:, joint]
        positions[joint] = positions[parent] + rotations[parent] @ (offsets[joint] * scale)
    return np.stack(positions, axis=1)


def make_smpl_motion(seed: int = 0, **kwargs) -> np.ndarray:
    return make_motion(SMPL_OFFSETS, SMPL22_SKELETON, seed=seed, **kwargs)


def make_kit_motion(seed: int = 0, **kwargs) -> np.ndarray:
    return make_motion(KIT_OFFSETS, KIT21_SKELETON, seed=seed, **kwargs)


def static_pose(offsets: np.ndarray, skeleton: Skeleton, frames: int = 6) -> np.ndarray:
    """The T-pose held still: (frames, J, 3)."""
    pose = np.zeros_like(offsets)
    for joint in range(len(offsets)):
        parent = skeleton.parents[joint]
        pose[joint] = offsets[joint] + (pose[parent] if parent >= 0 else 0)
    return np.repeat(pose[None], frames, axis=0)


OFFSETS = {"smpl22": SMPL_OFFSETS, "kit21": KIT_OFFSETS}
CASES = {
    "smpl22": (SMPL22_SKELETON, make_smpl_motion),
    "kit21": (KIT21_SKELETON, make_kit_motion),
}

# ----------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("name", CASES)
@pytest.mark.parametrize("seed", [0, 1])
def test_recovered_joints_equal_normalized_positions_without_last_frame(name, seed):
    skeleton, make = CASES[name]
    joints = make(seed=seed, initial_yaw=0.7 * seed, start=(3.0, -2.0))
    features = joints_to_features(joints, name)
    assert features.shape == (len(joints) - 1, skeleton.layout.dim)
    recovered = recover_joints(features)
    expected = normalize_motion_positions(joints, name)[:-1]
    np.testing.assert_allclose(recovered, expected, atol=1e-4)


def test_test_motion_turns_through_facing_minus_z():
    heading, _ = recover_root(joints_to_features(make_smpl_motion()))
    half_angle = np.arctan2(heading[:, 2], heading[:, 0])
    assert np.ptp(np.unwrap(2 * half_angle)) > 2 * np.pi  # more than a full turn


@pytest.mark.parametrize("name", CASES)
def test_mirrored_motion_recovers_to_mirrored_normalized_joints(name):
    _, make = CASES[name]
    joints = make(seed=3)
    mirrored = mirror_joints(joints, name)
    recovered = recover_joints(joints_to_features(mirrored, name))
    expected = mirror_joints(normalize_motion_positions(joints, name), name)[:-1]
    np.testing.assert_allclose(recovered, expected, atol=1e-4)


@pytest.mark.parametrize("name", CASES)
def test_mirror_negates_yaw_velocity_and_swaps_foot_contacts(name):
    skeleton, make = CASES[name]
    layout = skeleton.layout
    joints = make(seed=4)
    features = joints_to_features(joints, name, feet_threshold=0.004)
    mirrored = joints_to_features(mirror_joints(joints, name), name, feet_threshold=0.004)
    np.testing.assert_allclose(mirrored[:, layout.root_yaw_vel], -features[:, layout.root_yaw_vel], atol=1e-5)
    contacts, mirrored_contacts = features[:, layout.contacts], mirrored[:, layout.contacts]
    assert 0 < contacts.mean() < 1
    np.testing.assert_array_equal(
        mirrored_contacts, np.concatenate([contacts[:, 2:], contacts[:, :2]], axis=1)
    )


def test_mirroring_twice_gives_the_motion_back():
    joints = make_smpl_motion(seed=5)
    np.testing.assert_array_equal(mirror_joints(mirror_joints(joints)), joints)


# ----------------------------------------------------------------------------- numpy, torch, batches


@pytest.mark.parametrize("name", CASES)
def test_torch_and_numpy_give_the_same_features_and_joints(name):
    _, make = CASES[name]
    joints = make(seed=6).astype(np.float32)
    features = joints_to_features(joints, name)
    features_torch = joints_to_features(torch.from_numpy(joints), name)
    assert isinstance(features_torch, torch.Tensor) and features_torch.dtype == torch.float32
    np.testing.assert_array_equal(features_torch.numpy(), features)

    recovered = recover_joints(features)
    recovered_torch = recover_joints(torch.from_numpy(features))
    assert isinstance(recovered_torch, torch.Tensor) and recovered_torch.dtype == torch.float32
    np.testing.assert_allclose(recovered_torch.numpy(), recovered, atol=1e-5)
    recovered_double = recover_joints(torch.from_numpy(features).double())
    assert recovered_double.dtype == torch.float64
    np.testing.assert_allclose(recovered_double.numpy(), recovered, atol=1e-5)


def test_batched_input_equals_each_motion_alone():
    motions = np.stack([make_smpl_motion(seed=s, frames=40) for s in range(6)]).reshape(2, 3, 40, 22, 3)
    features = joints_to_features(motions)
    assert features.shape == (2, 3, 39, 263)
    for i in range(2):
        for j in range(3):
            np.testing.assert_allclose(features[i, j], joints_to_features(motions[i, j]), atol=1e-6)
    recovered = recover_joints(torch.from_numpy(features))
    assert recovered.shape == (2, 3, 39, 22, 3)
    for i in range(2):
        for j in range(3):
            np.testing.assert_allclose(recovered[i, j].numpy(), recover_joints(features[i, j]), atol=1e-5)


def test_recover_joints_is_differentiable_and_reads_only_root_and_ric():
    features = torch.from_numpy(joints_to_features(make_smpl_motion(seed=7, frames=30)))
    features.requires_grad_(True)
    recover_joints(features).square().sum().backward()
    grad = features.grad
    assert torch.isfinite(grad).all()
    assert (grad[:, : SMPL22_LAYOUT.ric.stop].abs().sum(dim=0) > 0).all()
    assert (grad[:, SMPL22_LAYOUT.ric.stop :] == 0).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_recover_joints_stays_on_the_gpu():
    features = torch.from_numpy(joints_to_features(make_smpl_motion(seed=8, frames=30)))
    recovered = recover_joints(features.cuda())
    assert recovered.device.type == "cuda"
    torch.testing.assert_close(recovered.cpu(), recover_joints(features), atol=1e-5, rtol=0)
    assert joints_to_features(torch.from_numpy(make_smpl_motion(frames=10)).cuda()).device.type == "cuda"


# ----------------------------------------------------------------------------- layout and contents


@pytest.mark.parametrize(("name", "dim"), [("smpl22", 263), ("kit21", 251)])
def test_features_have_the_dataset_dim_and_dtype_float32(name, dim):
    _, make = CASES[name]
    features = joints_to_features(make(seed=9, frames=25), name)
    assert features.shape == (24, dim) and features.dtype == np.float32
    assert recover_joints(features).shape == (24, dim // 12 + 1, 3)


@pytest.mark.parametrize(
    ("layout", "sizes"),
    [(SMPL22_LAYOUT, [1, 2, 1, 63, 126, 66, 4]), (KIT21_LAYOUT, [1, 2, 1, 60, 120, 63, 4])],
)
def test_feature_groups_have_the_dataset_sizes_in_order(layout, sizes):
    groups = list(layout.groups().values())
    assert [g.stop - g.start for g in groups] == sizes
    assert groups[0].start == 0 and all(a.stop == b.start for a, b in itertools.pairwise(groups))
    assert groups[-1].stop == layout.dim


def test_first_frame_features_are_unrotated_because_the_first_heading_is_identity():
    joints = make_smpl_motion(seed=10)
    layout = SMPL22_LAYOUT
    features = joints_to_features(joints)
    positions = normalize_motion_positions(joints)
    root_xz = positions[0, 0] * np.array([1, 0, 1])
    np.testing.assert_allclose(features[0, layout.ric], (positions[0, 1:] - root_xz).ravel(), atol=1e-6)
    np.testing.assert_allclose(features[0, layout.velocity], (positions[1] - positions[0]).ravel(), atol=1e-6)
    np.testing.assert_allclose(features[:, layout.root_height.start], positions[:-1, 0, 1], atol=1e-6)


@pytest.mark.parametrize("name", CASES)
def test_rot6d_features_rebuild_the_bones_by_forward_kinematics(name):
    skeleton, make = CASES[name]
    layout = skeleton.layout
    features = joints_to_features(make(seed=11), name).astype(np.float64)
    positions = normalize_motion_positions(make(seed=11), name).astype(np.float64)[:-1]
    heading, root = recover_root(features)
    rot6d = features[:, layout.rot6d].reshape(len(features), skeleton.num_joints - 1, 6)
    local = np.concatenate([heading[:, None], matrix_to_quat(rot6d_to_matrix(rot6d))], axis=1)
    rebuilt = forward_kinematics(local, root, rest_offsets(skeleton, positions[0]), skeleton)
    np.testing.assert_allclose(rebuilt, positions, atol=1e-4)


# (left shoulder, right shoulder, left hip, right hip), (toes), (ankles) of the test bodies
BODY_PARTS = {
    "smpl22": ((16, 17, 1, 2), [10, 11], [7, 8]),
    "kit21": ((8, 5, 16, 11), [15, 20], [13, 18]),
}


@pytest.mark.parametrize("name", CASES)
def test_a_motion_facing_plus_x_is_turned_to_face_plus_z(name):
    _, make = CASES[name]
    (l_shoulder, r_shoulder, l_hip, r_hip), toes, ankles = BODY_PARTS[name]
    joints = make(seed=12, initial_yaw=np.pi / 2)
    assert (joints[0, l_shoulder] - joints[0, r_shoulder])[2] < -0.2  # faces +X: its left is -Z
    positions = normalize_motion_positions(joints, name)[0]
    across = (positions[r_shoulder] - positions[l_shoulder]) + (positions[r_hip] - positions[l_hip])
    forward = np.cross([0.0, 1.0, 0.0], across / np.linalg.norm(across))
    np.testing.assert_allclose(forward / np.linalg.norm(forward), [0.0, 0.0, 1.0], atol=1e-6)
    assert (positions[toes, 2] > positions[ankles, 2]).all()  # toes ahead of the ankles


def test_features_do_not_depend_on_the_starting_heading_or_place():
    reference = joints_to_features(make_smpl_motion(seed=13))
    moved = joints_to_features(make_smpl_motion(seed=13, initial_yaw=2.0, start=(5.0, -7.0)))
    np.testing.assert_allclose(moved, reference, atol=2e-5)


def test_motion_is_put_on_the_floor_at_the_origin():
    positions = normalize_motion_positions(
        make_smpl_motion(seed=14, start=(4.0, 1.0)) + np.array([0.0, 0.5, 0.0])
    )
    assert positions[..., 1].min() == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(positions[0, 0, [0, 2]], [0.0, 0.0], atol=1e-6)


def test_heading_uses_shoulders_minus_hips_smoothed_and_identity_at_frame_zero():
    # Hips twisted 40 degrees against the shoulders: the facing of steps 2-4 (hips + shoulders)
    # and the inverse-kinematics heading (shoulders - hips) disagree by a known angle.
    pose = static_pose(SMPL_OFFSETS, SMPL22_SKELETON)
    twist = yaw_matrix(np.asarray(np.deg2rad(40.0)))
    legs = [1, 2, 4, 5, 7, 8, 10, 11]
    pose[:, legs] = (pose[:, legs] - pose[:, :1]) @ twist.T + pose[:, :1]
    features = joints_to_features(pose)
    positions = normalize_motion_positions(pose)[0]
    shoulders = positions[17] - positions[16]
    hips = positions[2] - positions[1]
    across = (shoulders - hips) / np.linalg.norm(shoulders - hips)
    forward = np.cross([0.0, 1.0, 0.0], across)
    expected_half_turn = -0.5 * np.arctan2(forward[0], forward[2])
    assert abs(expected_half_turn) > 0.05
    yaw_velocity = features[:, SMPL22_LAYOUT.root_yaw_vel.start]
    assert yaw_velocity[0] == pytest.approx(expected_half_turn, abs=1e-5)
    np.testing.assert_allclose(yaw_velocity[1:], 0.0, atol=1e-6)


def test_heading_is_smoothed_over_time_by_a_gaussian_of_sigma_20_frames():
    # At frame 100 the body turns 60 degrees, rolls 45 degrees (leaning sideways) and grows by
    # half at once (the across vector is normalised, so its length does not count).
    # The heading r(t) follows up x across(unit), blurred over time by exp(-x^2 / (2 * 20^2)),
    # |x| <= 80, before it is normalised: so it starts turning at frame 20, and the leaning
    # half, whose forward vector is shorter by cos(45 degrees), weighs less in the blur.
    turn, roll, switch, frames = np.deg2rad(60.0), np.deg2rad(45.0), 100, 200
    pose = static_pose(SMPL_OFFSETS, SMPL22_SKELETON, frames=frames)
    lean = yaw_matrix(np.asarray(turn)) @ axis_angle_to_matrix(np.array([0.0, 0.0, roll]))
    pose[switch:] = 1.5 * (pose[switch:] - pose[:1, :1]) @ lean.T + pose[:1, :1]
    yaw_velocity = joints_to_features(pose)[:, SMPL22_LAYOUT.root_yaw_vel.start].astype(np.float64)

    x = np.arange(-80, 81)
    weights = np.exp(-(x**2) / (2 * 20.0**2))
    turned = np.cos(roll) * weights[x >= 0].sum() / weights.sum()  # in the blurred forward at frame 100
    blurred_angle = np.arctan2(
        turned * np.sin(turn), 1 - weights[x >= 0].sum() / weights.sum() + turned * np.cos(turn)
    )
    # half angles: r(t) = (cos a, 0, sin a, 0) turns forward(t) back onto +Z
    assert yaw_velocity[:switch].sum() == pytest.approx(-blurred_angle / 2, abs=1e-5)
    assert yaw_velocity.sum() == pytest.approx(-turn / 2, abs=1e-5)
    np.testing.assert_array_equal(yaw_velocity[: switch - 81], 0.0)
    assert abs(yaw_velocity[switch - 81]) > 0  # frame 20 is the first whose window reaches 100
    np.testing.assert_array_equal(yaw_velocity[switch + 80 :], 0.0)


# ----------------------------------------------------------------------------- foot contacts


@pytest.mark.parametrize(
    ("name", "left_foot", "right_foot"), [("smpl22", [7, 10], [8, 11]), ("kit21", [19, 20], [14, 15])]
)
@pytest.mark.parametrize(("step", "expected_right"), [(0.0, 1.0), (0.03, 1.0), (0.06, 0.0)])
def test_contacts_are_one_for_a_still_foot_and_zero_for_a_moving_one(
    name, left_foot, right_foot, step, expected_right
):
    skeleton, _ = CASES[name]
    joints = static_pose(OFFSETS[name], skeleton, frames=10)
    joints[:, right_foot, 2] += step * np.arange(10)[:, None]  # the right foot walks ahead
    contacts = joints_to_features(joints, name, feet_threshold=0.002)[:, skeleton.layout.contacts]
    assert set(np.unique(contacts)) <= {0.0, 1.0}
    np.testing.assert_array_equal(contacts[:, :2], 1.0)  # the still left foot comes first
    np.testing.assert_array_equal(contacts[:, 2:], expected_right)
    joints[:, left_foot, 0] += 0.1 * np.arange(10)[:, None]
    np.testing.assert_array_equal(
        joints_to_features(joints, name, feet_threshold=0.002)[:, skeleton.layout.contacts][:, :2], 0.0
    )


def test_feet_threshold_is_on_squared_displacement():
    joints = static_pose(SMPL_OFFSETS, SMPL22_SKELETON, frames=4)
    joints[:, [7, 10], 0] += 0.05 * np.arange(4)[:, None]  # 0.0025 m^2 per frame
    left = SMPL22_LAYOUT.contacts.start + np.arange(2)
    np.testing.assert_array_equal(joints_to_features(joints, feet_threshold=0.003)[:, left], 1.0)
    np.testing.assert_array_equal(joints_to_features(joints, feet_threshold=0.002)[:, left], 0.0)


def test_skeletons_hold_the_datasets_tables():
    smpl, kit = SMPL22_SKELETON, KIT21_SKELETON
    assert smpl.kinematic_chains == (
        (0, 2, 5, 8, 11),
        (0, 1, 4, 7, 10),
        (0, 3, 6, 9, 12, 15),
        (9, 14, 17, 19, 21),
        (9, 13, 16, 18, 20),
    )
    assert kit.kinematic_chains == (
        (0, 11, 12, 13, 14, 15),
        (0, 16, 17, 18, 19, 20),
        (0, 1, 2, 3, 4),
        (3, 5, 6, 7),
        (3, 8, 9, 10),
    )
    x, y, z = (1, 0, 0), (0, 1, 0), (0, 0, 1)
    nx, ny = (-1, 0, 0), (0, -1, 0)
    assert smpl.rest_directions == (
        (0, 0, 0),
        x,
        nx,
        y,
        ny,
        ny,
        y,
        ny,
        ny,
        y,
        z,
        z,
        y,
        x,
        nx,
        z,
        ny,
        ny,
        ny,
        ny,
        ny,
        ny,
    )
    assert kit.rest_directions == (
        (0, 0, 0),
        y,
        y,
        y,
        y,
        x,
        ny,
        ny,
        nx,
        ny,
        ny,
        x,
        ny,
        ny,
        z,
        z,
        nx,
        ny,
        ny,
        z,
        z,
    )
    assert (smpl.left_feet, smpl.right_feet, kit.left_feet, kit.right_feet) == (
        (7, 10),
        (8, 11),
        (19, 20),
        (14, 15),
    )
    facing = [
        (s.facing.right_hip, s.facing.left_hip, s.facing.right_shoulder, s.facing.left_shoulder)
        for s in (smpl, kit)
    ]
    assert facing == [(2, 1, 17, 16), (11, 16, 5, 8)]
    assert (smpl.feet_threshold, kit.feet_threshold) == (0.002, 0.05)


# ----------------------------------------------------------------------------- retargeting


@pytest.mark.parametrize(("name", "leg_bones"), [("smpl22", [5, 8]), ("kit21", [17, 18])])
def test_retargeting_adopts_reference_bone_lengths_and_scales_the_root_by_the_leg(name, leg_bones):
    skeleton, make = CASES[name]
    joints = make(seed=15, frames=40)
    bone_scale = np.full(skeleton.num_joints, 1.1)
    bone_scale[leg_bones] = 1.3  # the leg whose length sets the root's scale
    pose = static_pose(OFFSETS[name] * bone_scale[:, None], skeleton, frames=1)[0]
    reference = np.stack([pose, 0.5 * pose])  # a motion: its first frame counts
    retargeted = retarget_joints(joints, reference, name)
    expected_lengths = np.broadcast_to(bone_lengths(pose, skeleton), (40, skeleton.num_joints))
    np.testing.assert_allclose(bone_lengths(retargeted, skeleton), expected_lengths, atol=1e-5)
    np.testing.assert_allclose(retargeted[:, 0], joints[:, 0] * 1.3, atol=1e-5)

    def unit_bones(x):
        bones = x[:, 1:] - x[:, list(skeleton.parents[1:])]
        return bones / np.linalg.norm(bones, axis=-1, keepdims=True)

    np.testing.assert_allclose(unit_bones(retargeted), unit_bones(joints), atol=1e-5)
    recovered = recover_joints(joints_to_features(joints, name, reference=reference))
    np.testing.assert_allclose(recovered, normalize_motion_positions(retargeted, name)[:-1], atol=1e-4)


def test_retargeting_to_the_motions_own_pose_changes_nothing():
    joints = make_kit_motion(seed=17, frames=30)
    np.testing.assert_allclose(
        joints_to_features(joints, "kit21", reference=joints),
        joints_to_features(joints, "kit21"),
        atol=1e-5,
    )


@pytest.mark.parametrize("name", CASES)
def test_forward_kinematics_inverts_inverse_kinematics(name):
    skeleton, make = CASES[name]
    joints = make(seed=18, frames=30)
    local = inverse_kinematics(joints, skeleton)
    rebuilt = forward_kinematics(local, joints[:, 0], rest_offsets(skeleton, joints[0]), skeleton)
    np.testing.assert_allclose(rebuilt, joints, atol=1e-9)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("shape", "skeleton", "fragments"),
    [
        ((22, 3), "smpl22", ["joints", "(22, 3)", "(..., T, 22, 3)"]),
        ((10, 21, 3), "smpl22", ["joints", "(10, 21, 3)", "(..., T, 22, 3)", "kit21"]),
        ((10, 22, 3), "kit21", ["joints", "(10, 22, 3)", "(..., T, 21, 3)", "smpl22"]),
        ((10, 22, 2), "smpl22", ["joints", "(10, 22, 2)", "(..., T, 22, 3)"]),
        ((1, 22, 3), "smpl22", ["joints", "T=1", "at least 2 frames"]),
    ],
)
def test_joints_of_the_wrong_shape_are_rejected_with_what_was_expected(shape, skeleton, fragments):
    with pytest.raises(ValueError) as error:
        joints_to_features(np.zeros(shape), skeleton)
    for fragment in fragments:
        assert fragment in str(error.value)


def test_joints_with_nan_are_rejected_naming_where():
    joints = make_smpl_motion(seed=19, frames=10)
    joints[3, 5, 1] = np.nan
    with pytest.raises(ValueError, match=r"joints: 1 of 660 values are NaN.*\(3, 5, 1\).*finite"):
        joints_to_features(joints)


@pytest.mark.parametrize(
    ("shape", "skeleton", "fragments"),
    [
        ((263,), None, ["features", "(263,)", "(..., T, D)"]),
        ((10, 100), None, ["features", "(10, 100)", "100", "12 * num_joints - 1"]),
        ((10, 263), "kit21", ["features", "(10, 263)", "kit21", "251"]),
    ],
)
def test_features_of_the_wrong_shape_are_rejected_with_what_was_expected(shape, skeleton, fragments):
    with pytest.raises(ValueError) as error:
        recover_joints(np.zeros(shape, dtype=np.float32), skeleton)
    for fragment in fragments:
        assert fragment in str(error.value)


def test_unknown_skeleton_names_and_bad_references_are_rejected():
    with pytest.raises(ValueError, match=r"skeleton='smpl24'.*\['kit21', 'smpl22'\]"):
        joints_to_features(np.zeros((5, 22, 3)), "smpl24")
    with pytest.raises(ValueError, match=r"reference: .*\(22, 3\).*got shape \(21, 3\)"):
        joints_to_features(make_smpl_motion(frames=5), reference=np.zeros((21, 3)))


# ----------------------------------------------------------------------------- the smoothing filter


def test_gaussian_kernel_has_radius_four_sigma_and_sums_to_one():
    kernel = gaussian_kernel1d(20.0)
    assert len(kernel) == 161 and kernel.sum() == pytest.approx(1.0)
    impulse = np.zeros(401)
    impulse[200] = 1.0
    np.testing.assert_allclose(gaussian_filter1d(impulse, 20.0)[120:281], kernel, atol=1e-15)
    assert (gaussian_filter1d(impulse, 20.0)[:120] == 0).all()


def test_gaussian_filter_holds_the_edge_value_beyond_the_ends():
    kernel = gaussian_kernel1d(20.0)
    signal = np.zeros((50, 3))
    signal[0] = 1.0  # "nearest": every sample before the start is 1 too
    smoothed = gaussian_filter1d(signal, 20.0, axis=0)
    np.testing.assert_allclose(smoothed[0], kernel[:81].sum(), atol=1e-12)
    np.testing.assert_allclose(gaussian_filter1d(np.full(7, 2.5), 20.0), 2.5)


# ----------------------------------------------------------------------------- quaternions


def random_quats(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def test_quaternion_rotation_matches_its_matrix_and_products_compose():
    q, r = random_quats(50, 1), random_quats(50, 2)
    v = np.random.default_rng(3).normal(size=(50, 3))
    np.testing.assert_allclose(qrot(q, v), (quat_to_matrix(q) @ v[..., None])[..., 0], atol=1e-12)
    np.testing.assert_allclose(qrot(qmul(q, r), v), qrot(q, qrot(r, v)), atol=1e-12)
    np.testing.assert_allclose(qrot(qinv(q), qrot(q, v)), v, atol=1e-12)


def test_matrix_to_quat_inverts_quat_to_matrix_up_to_sign():
    q = random_quats(200, 4)
    q[:4] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]  # each branch of the read-off
    back = matrix_to_quat(quat_to_matrix(q))
    assert (back[:, 0] >= 0).all()
    np.testing.assert_allclose(back * np.sign((back * q).sum(-1, keepdims=True)), q, atol=1e-12)


def test_six_d_rotation_is_the_first_two_matrix_columns_and_inverts():
    q = random_quats(20, 5)
    m = quat_to_matrix(q)
    np.testing.assert_allclose(
        quat_to_rot6d(q), np.concatenate([m[:, :, 0], m[:, :, 1]], axis=-1), atol=1e-12
    )
    np.testing.assert_allclose(rot6d_to_matrix(matrix_to_rot6d(m)), m, atol=1e-12)


def test_qbetween_turns_one_direction_onto_another_even_when_opposite():
    rng = np.random.default_rng(6)
    v0, v1 = rng.normal(size=(30, 3)), rng.normal(size=(30, 3))
    v1[0] = -2.0 * v0[0]
    v0[1], v1[1] = [1.0, 0.0, 0.0], [-3.0, 0.0, 0.0]
    turned = qrot(qbetween(v0, v1), v0)
    np.testing.assert_allclose(
        turned / np.linalg.norm(turned, axis=-1, keepdims=True),
        v1 / np.linalg.norm(v1, axis=-1, keepdims=True),
        atol=1e-9,
    )


def test_make_continuous_removes_sign_flips_keeping_rotations():
    q = random_quats(1, 7).repeat(6, axis=0) * np.array([1, -1, -1, 1, -1, 1])[:, None]
    fixed = make_continuous(q)
    assert ((fixed[1:] * fixed[:-1]).sum(-1) > 0).all()
    np.testing.assert_allclose(np.abs(fixed), np.abs(q))


def test_quaternion_helpers_agree_between_numpy_and_torch():
    q, r = random_quats(10, 8), random_quats(10, 9)
    v = np.random.default_rng(10).normal(size=(10, 3))
    for fn, args in [(qmul, (q, r)), (qrot, (q, v)), (qbetween, (v, q[:, 1:])), (quat_to_rot6d, (q,))]:
        np.testing.assert_allclose(fn(*map(torch.from_numpy, args)).numpy(), fn(*args), atol=1e-12)
    m = quat_to_matrix(q)
    np.testing.assert_allclose(matrix_to_quat(torch.from_numpy(m)).numpy(), matrix_to_quat(m), atol=1e-12)
