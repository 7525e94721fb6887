"""The BVH reader, forward kinematics and writer of datamodules.bvh.

Round trips on random rigs (a random tree, offsets, a rotation order per joint, position channels
anywhere) against an independent forward kinematics by quaternions; small hand-written files
with known positions; every kind of malformed file named with its line and what was expected;
and a fuzzer over BVH text that sees nothing but a BVHError naming the file, and never a hang.
"""

from __future__ import annotations

import os
from datetime import timedelta

import numpy as np
import pytest
from guards import time_limit
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datamodules import MotionDataError
from datamodules.bvh import (
    CHANNELS,
    ORDERS,
    BVHError,
    euler_to_matrix,
    forward_kinematics,
    parse_bvh,
    read_bvh,
    rotations_to_euler,
    write_bvh,
)
from motion_rvq.features.quaternion import qmul, qrot, quat_to_matrix

# ---------------------------------------------------------------------- an independent kinematics
# (quaternion composition with the feature pipeline's quaternions, not rotation matrices)


def axis_quaternion(letter: str, degrees: np.ndarray) -> np.ndarray:
    """(T,) angles about the axis X, Y or Z -> (T, 4) quaternions."""
    half = np.radians(degrees) / 2
    q = np.zeros((len(half), 4))
    q[:, 0], q[:, 1 + "XYZ".index(letter)] = np.cos(half), np.sin(half)
    return q


def quaternion_fk(names, parents, offsets, channels, motion):
    """Global positions and quaternions, one joint at a time, by quaternion composition."""
    frames = len(motion)
    positions, quats, start = {}, {}, 0
    for j in range(len(names)):
        q = np.tile([1.0, 0.0, 0.0, 0.0], (frames, 1))
        t = np.tile(np.asarray(offsets[j], dtype=np.float64), (frames, 1))
        for k, channel in enumerate(channels[j]):
            value = motion[:, start + k]
            axis = "XYZ".index(channel[0])
            if channel.endswith("position"):
                t[:, axis] += value
            else:
                q = qmul(q, axis_quaternion(channel[0], value))
        start += len(channels[j])
        p = parents[j]
        if p < 0:
            positions[j], quats[j] = t, q
        else:
            positions[j], quats[j] = positions[p] + qrot(quats[p], t), qmul(quats[p], q)
    stacked = np.stack([positions[j] for j in range(len(names))], axis=1)
    return stacked, quat_to_matrix(np.stack([quats[j] for j in range(len(names))], axis=1))


# ---------------------------------------------------------------------- random rigs


def random_rig(rng: np.random.Generator, frames: int = 12):
    """A random tree of 5-30 joints (parents before children), offsets, orders, angles and root path."""
    count = int(rng.integers(5, 31))
    parents = np.array([-1] + [int(rng.integers(0, j)) for j in range(1, count)])
    offsets = rng.normal(0.0, 0.3, (count, 3))
    offsets[0] = 0.0
    orders = [ORDERS[i] for i in rng.integers(0, 6, count)]
    angles = rng.uniform(-180.0, 180.0, (frames, count, 3))
    root = rng.normal(0.0, 1.0, (frames, 3))
    names = [f"joint_{j}" for j in range(count)]
    return names, parents, offsets, orders, angles, root


def bvh_text(names, parents, offsets, channels, motion, frame_time="0.05", indent="  ") -> str:
    """A BVH file in the order given (each joint after its parent, depth first), any channels."""
    children = {j: [k for k in range(len(names)) if parents[k] == j] for j in range(len(names))}
    lines = ["HIERARCHY"]

    def joint(j: int, depth: int) -> None:
        pad = indent * depth
        lines.extend([f"{pad}{'ROOT' if parents[j] < 0 else 'JOINT'} {names[j]}", pad + "{"])
        lines.append(f"{pad}{indent}OFFSET {' '.join(repr(float(x)) for x in offsets[j])}")
        lines.append(f"{pad}{indent}CHANNELS {len(channels[j])} {' '.join(channels[j])}".rstrip())
        for child in children[j]:
            joint(child, depth + 1)
        if not children[j]:
            lines.extend([f"{pad}{indent}End Site", f"{pad}{indent}{{", f"{pad}{indent * 2}OFFSET 0 1 0"])
            lines.append(f"{pad}{indent}}}")
        lines.append(pad + "}")

    joint(0, 0)
    lines += ["MOTION", f"Frames: {len(motion)}", f"Frame Time: {frame_time}"]
    lines += [" ".join(repr(float(v)) for v in row) for row in motion]
    return "\n".join(lines) + "\n"


def depth_first(parents) -> list[int]:
    children = {j: [k for k in range(len(parents)) if parents[k] == j] for j in range(len(parents))}
    order, stack = [], [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack += reversed(children[j])
    return order


def assert_same_fk(bvh) -> None:
    positions, rotations = forward_kinematics(bvh)
    expected, matrices = quaternion_fk(bvh.names, bvh.parents, bvh.offsets, bvh.channels, bvh.motion)
    scale = max(1.0, float(np.abs(expected).max()))
    np.testing.assert_allclose(positions, expected, rtol=1e-9, atol=1e-9 * scale)
    np.testing.assert_allclose(rotations, matrices, rtol=0, atol=1e-12)
    assert positions.shape == (len(bvh.motion), len(bvh.names), 3) and positions.dtype == np.float64


@pytest.mark.parametrize("seed", range(8))
def test_random_rigs_written_and_read_back_give_the_same_rig_and_fk(tmp_path, seed):
    rng = np.random.default_rng(seed)
    names, parents, offsets, orders, angles, root = random_rig(rng)
    path = write_bvh(tmp_path / "rig.bvh", names, parents, offsets, angles, orders, root, fps=120)
    bvh = read_bvh(path)
    order = depth_first(parents)  # the written order: depth first, children in index order
    assert bvh.names == [names[j] for j in order] and bvh.fps == 120.0 and bvh.path == str(path)
    back = {j: i for i, j in enumerate(order)}
    assert [back.get(int(parents[j]), -1) for j in order] == bvh.parents.tolist()
    np.testing.assert_allclose(bvh.offsets, offsets[order], rtol=0, atol=5e-10)
    assert bvh.channels[0] == (*CHANNELS[:3], *(f"{a}rotation" for a in orders[0]))
    assert all(bvh.channels[i] == tuple(f"{a}rotation" for a in orders[j]) for i, j in enumerate(order) if i)
    written = np.concatenate([root, angles[:, order].reshape(len(angles), -1)], axis=1)
    np.testing.assert_allclose(bvh.motion, written, rtol=0, atol=5e-10)
    leaves = {i for i, j in enumerate(order) if j not in parents}
    assert set(bvh.end_sites) == leaves
    assert_same_fk(bvh)
    # the FK's global positions are those of the written angles (to the written precision)
    channels = [tuple(f"{a}rotation" for a in o) for o in orders]
    channels[0] = CHANNELS[:3] + channels[0]
    unrounded = np.concatenate([root, angles.reshape(len(angles), -1)], axis=1)
    expected, _ = quaternion_fk(names, parents, offsets, channels, unrounded)
    np.testing.assert_allclose(forward_kinematics(bvh)[0], expected[:, order], rtol=0, atol=1e-7)


@pytest.mark.parametrize("seed", range(6))
def test_random_channels_with_positions_anywhere_and_any_order_match_the_quaternion_fk(seed):
    rng = np.random.default_rng(100 + seed)
    names, parents, offsets, _, _, _ = random_rig(rng)
    channels = []
    for _ in names:
        chosen = [c for c in CHANNELS if rng.random() < 0.6]
        channels.append(tuple(rng.permutation(chosen).tolist()))
    channels[0] = channels[0] or ("Yrotation",)
    width = sum(len(c) for c in channels)
    motion = rng.uniform(-180.0, 180.0, (9, width))
    order = depth_first(parents)
    text = bvh_text(
        [names[j] for j in order],
        [order.index(parents[j]) if parents[j] >= 0 else -1 for j in order],
        offsets[order],
        [channels[j] for j in order],
        motion,
        indent="\t",
    )
    bvh = parse_bvh(text, "random.bvh")
    assert bvh.channels == [channels[j] for j in order]
    np.testing.assert_array_equal(bvh.motion, motion)  # repr() of a float64 reads back exactly
    assert_same_fk(bvh)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_angles_and_matrices_invert_each_other_in_every_order(order):
    rng = np.random.default_rng(ORDERS.index(order))
    angles = rng.uniform(-179.9, 179.9, (2000, 3))
    angles[:, 1] = rng.uniform(-89.9, 89.9, 2000)
    matrices = euler_to_matrix(angles, order)
    np.testing.assert_allclose(rotations_to_euler(matrices, order), angles, rtol=0, atol=1e-9)
    identity = np.broadcast_to(np.eye(3), matrices.shape)
    np.testing.assert_allclose(matrices @ np.swapaxes(matrices, -1, -2), identity, atol=1e-12)
    # the matrices are the product of the elementary rotations in the order's letters (intrinsic)
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (len(angles), 1))
    for k, letter in enumerate(order):
        quats = qmul(quats, axis_quaternion(letter, angles[:, k]))
    np.testing.assert_allclose(matrices, quat_to_matrix(quats), atol=1e-12)
    # at gimbal lock (middle angle +-90) the angles are not unique, but they give the same matrix
    locked = angles.copy()
    locked[:, 1] = rng.choice([-90.0, 90.0], len(angles))
    same = euler_to_matrix(locked, order)
    np.testing.assert_allclose(euler_to_matrix(rotations_to_euler(same, order), order), same, atol=1e-9)
    with pytest.raises(ValueError, match="rotation order 'XXY'"):
        euler_to_matrix(angles, "XXY")


# ---------------------------------------------------------------------- hand-written files

CHAIN = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Ankle
    {
      OFFSET 0 -20 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 0 5
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
1 2 3 0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 90 0 0 0 0
"""  # lines 1-24: the Frames: line is 22, the frames 24 and 25


def test_a_chain_with_90_degree_rotations_gives_the_known_positions():
    bvh = parse_bvh(CHAIN, "chain.bvh")
    assert bvh.names == ["Hips", "Knee", "Ankle"] and bvh.parents.tolist() == [-1, 0, 1]
    assert bvh.fps == 30.0 and bvh.frame_time == 0.0333333 and bvh.motion.shape == (2, 12)
    np.testing.assert_array_equal(bvh.end_sites[2], [0.0, 0.0, 5.0])
    assert bvh.columns(1) == slice(6, 9)
    positions, rotations = forward_kinematics(bvh)
    # frame 0: the rest pose moved by (1, 2, 3)
    np.testing.assert_allclose(positions[0], [[1, 2, 3], [1, -8, 3], [1, -28, 3]], atol=1e-12)
    # frame 1: the hips turn 90 degrees about Z (the leg points along +X), the knee 90 about X
    # (in the hips' frame): the shin then points along -Z
    np.testing.assert_allclose(positions[1], [[1, 2, 3], [11, 2, 3], [11, 2, -17]], atol=1e-12)
    np.testing.assert_allclose(rotations[1, 0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(rotations[1, 2], rotations[1, 1], atol=0)  # the ankle does not turn


def test_position_channels_on_a_joint_and_rotations_listed_before_positions():
    text = (
        CHAIN.replace(
            "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
            "CHANNELS 6 Zrotation Xrotation Yrotation Xposition Yposition Zposition",
        )
        .replace(
            "    CHANNELS 3 Zrotation Xrotation Yrotation\n    JOINT",
            "    CHANNELS 4 Yposition Zrotation Xrotation Yrotation\n    JOINT",
        )
        .replace(
            "1 2 3 90 0 0 0 90 0 0 0 0",
            "0 90 0 1 2 3   1.5 0 0 0   0 0 0",
        )
        .replace(
            "1 2 3 0 0 0 0 0 0 0 0 0",
            "90 0 0 1 2 3   0.5 0 0 0   0 0 0",
        )
    )
    bvh = parse_bvh(text, "moved.bvh")
    assert bvh.channels[0] == ("Zrotation", "Xrotation", "Yrotation", "Xposition", "Yposition", "Zposition")
    assert bvh.channels[1] == ("Yposition", "Zrotation", "Xrotation", "Yrotation")
    positions, _ = forward_kinematics(bvh)
    # frame 0: the translation is applied outside the rotation whatever the order listed: the hips
    # are at (1, 2, 3), turned 90 about Z; the knee's translation (0, -10 + 0.5, 0) turns to +X
    np.testing.assert_allclose(positions[0], [[1, 2, 3], [10.5, 2, 3], [30.5, 2, 3]], atol=1e-12)
    # frame 1: the hips turn 90 about X: (0, -8.5, 0) -> (0, 0, -8.5)
    np.testing.assert_allclose(positions[1], [[1, 2, 3], [1, 2, -5.5], [1, 2, -25.5]], atol=1e-12)
    assert_same_fk(bvh)


def test_whitespace_crlf_tabs_blank_lines_names_with_spaces_and_uppercase_channels():
    text = (
        CHAIN.replace("ROOT Hips", "ROOT Hips Main")
        .replace("JOINT Knee\n  {", "JOINT Left Knee {")  # the brace on the name's line
        .replace("    OFFSET 0 -10 0", "\tOFFSET\t0\t-10 0   ")
        .replace("Frames: 2", "\n\nFrames:   2")
        .replace(FRAME_1 + "\n", "\n " + FRAME_1.replace(" ", "  ") + "\t\n\n")
        .replace("Xrotation", "XROTATION")
    )
    bvh = parse_bvh("\ufeff" + text.replace("\n", "\r\n"), "spaced.bvh")
    assert bvh.names == ["Hips Main", "Left Knee", "Ankle"] and bvh.motion.shape == (2, 12)
    assert bvh.channels[1] == ("Zrotation", "Xrotation", "Yrotation")
    np.testing.assert_array_equal(forward_kinematics(bvh)[0], forward_kinematics(parse_bvh(CHAIN))[0])


def test_long_files_are_parsed_in_chunks_and_a_bad_frame_far_in_is_named_by_its_line():
    rng = np.random.default_rng(7)
    motion = rng.uniform(-90, 90, (20_000, 3))
    text = bvh_text(["Root"], [-1], [[0.0, 0.0, 0.0]], [("Zrotation", "Xrotation", "Yrotation")], motion)
    lines = text.split("\n")
    first = lines.index("Frame Time: 0.05") + 1  # 0-based index of the first frame
    bvh = parse_bvh(text, "long.bvh")
    np.testing.assert_array_equal(bvh.motion, motion)
    for frame, bad, message in [
        (15_000, "1 2", "frame 15001 has 2 values; expected 3, one per channel"),
        (12_345, "1 nan 2", "frame 12346 holds nan (Root Xrotation); expected finite numbers"),
        (9_000, "1 2 x", "'x' in frame 9001 (Root Yrotation); expected numbers"),
    ]:
        broken = lines.copy()
        broken[first + frame] = bad
        with pytest.raises(BVHError) as err:
            parse_bvh("\n".join(broken), "long.bvh")
        assert str(err.value) == f"long.bvh:{first + frame + 1}: {message}"


def test_fps_is_rounded_only_near_an_integer():
    assert parse_bvh(CHAIN.replace("0.0333333", "0.008333"), "x").fps == 120.0
    assert parse_bvh(CHAIN.replace("0.0333333", "0.04"), "x").fps == 25.0
    assert parse_bvh(CHAIN.replace("0.0333333", "0.03"), "x").fps == pytest.approx(33.3333333)


# ---------------------------------------------------------------------- malformed files

FRAME_1, FRAME_2 = "1 2 3 0 0 0 0 0 0 0 0 0", "1 2 3 90 0 0 0 90 0 0 0 0"
MALFORMED = {  # name -> (old, new, line, message part)
    "truncated": (FRAME_2 + "\n", "", 24, "truncated MOTION block: the file ends after 1 frames; expected 2 ('Frames:' at line 22)"),
    "truncated inside a frame": (FRAME_2 + "\n", FRAME_2[:9], 25, "frame 2 has 4 values; expected 12, one per channel"),
    "a value too many": (FRAME_1, FRAME_1 + " 7", 24, "frame 1 has 13 values; expected 12, one per channel"),
    "a frame too many": (FRAME_2, FRAME_2 + "\n" + FRAME_1, 26, "more frames than 'Frames:' at line 22; expected 2"),
    "unknown channel": ("Zrotation Xrotation Yrotation\n    JOINT", "Zrotation Qrotation Yrotation\n    JOINT", 9,
                        "unknown channel 'Qrotation'; expected one of Xposition, Yposition, Zposition, Xrotation"),
    "a channel twice": ("Zrotation Xrotation Yrotation\n    JOINT", "Zrotation Xrotation Zrotation\n    JOINT", 9,
                        "Zrotation twice in 'Knee'; expected each channel at most once"),
    "too many channels": ("CHANNELS 6", "CHANNELS 7", 5, "channel count '7'; expected the number of channels (0 to 6)"),
    "empty hierarchy": (CHAIN[10:CHAIN.index("MOTION")], "", 2, "empty hierarchy; expected ROOT <name> { ... } after HIERARCHY"),
    "empty file": (CHAIN, "  \n", 1, "the file is empty; expected HIERARCHY"),
    "no HIERARCHY": ("HIERARCHY\n", "", 1, "the file starts with 'ROOT'; expected HIERARCHY as its first word"),
    "unclosed brace": ("    }\n  }\n}\n", "    }\n  }\n", 20,
                       "the hierarchy ends (at MOTION, line 20) inside 'Hips' (line 2): unbalanced braces; expected '}' closing it"),
    "a file cut in the hierarchy": (CHAIN[CHAIN.index("      CHANNELS 3"):], "", 12,
                                    "the hierarchy ends (at end of file) inside 'Ankle' (line 10): unbalanced braces"),
    "a file cut after a joint name": (CHAIN[CHAIN.index("    {\n      OFFSET 0 -20"):], "", 10,
                                      "the hierarchy ends (at end of file); expected '{' after the joint name"),
    "a brace that closes nothing": ("}\nMOTION", "}\n}\nMOTION", 21, "'}' that closes nothing: the braces are unbalanced; expected MOTION"),
    "JOINT outside the ROOT": ("}\nMOTION", "}\nJOINT Extra\n{\nOFFSET 0 0 0\n}\nMOTION", 21,
                               "JOINT outside a ROOT; expected every JOINT inside the braces of the ROOT"),
    "a second ROOT": ("}\nMOTION", "}\nROOT Other\n{\nOFFSET 0 0 0\n}\nMOTION", 21,
                      "a second ROOT (the first at line 2): not one tree; expected a single ROOT, then MOTION"),
    "a joint its own ancestor": ("JOINT Ankle", "JOINT Hips", 10,
                                 "joint name 'Hips' again (first at line 2): not a tree; expected a new name for each joint"),
    "unknown keyword": ("    OFFSET 0 -10 0", "    OFFSET 0 -10 0\n    ROTATION 1 2 3", 9,
                        "unknown keyword 'ROTATION'; expected OFFSET, CHANNELS, JOINT, End Site or '}'"),
    "no OFFSET": ("    OFFSET 0 -10 0\n", "", 18, "joint 'Knee' (line 6) has no OFFSET; expected OFFSET x y z in it"),
    "NaN in an OFFSET": ("OFFSET 0 -10 0", "OFFSET 0 nan 0", 8, "'nan' after OFFSET; expected three finite numbers after OFFSET"),
    "NaN in a frame": (FRAME_2, FRAME_2.replace(" 90 0 0 0 0", " 90 nan 0 0 0"), 25, "frame 2 holds nan (Knee Yrotation); expected finite numbers"),
    "Inf in a frame": (FRAME_1, FRAME_1.replace("1 2 3", "1 -inf 3"), 24, "frame 1 holds -inf (Hips Yposition); expected finite numbers"),
    "not a number": (FRAME_1, FRAME_1.replace("1 2 3", "1 2,5 3"), 24, "'2,5' in frame 1 (Hips Yposition); expected numbers"),
    "frame time zero": ("Frame Time: 0.0333333", "Frame Time: 0", 23, "'Frame Time: 0' after Frames:; expected 'Frame Time: <seconds>' > 0"),
    "frame time negative": ("Frame Time: 0.0333333", "Frame Time: -0.1", 23, "expected 'Frame Time: <seconds>' > 0"),
    "frame time NaN": ("Frame Time: 0.0333333", "Frame Time: nan", 23, "expected 'Frame Time: <seconds>' > 0"),
    "no Frames:": ("Frames: 2\n", "", 22, "'Frame Time: 0.0333333' after MOTION; expected 'Frames: <count>' >= 1"),
    "zero frames": ("Frames: 2", "Frames: 0", 22, "'Frames: 0' after MOTION; expected 'Frames: <count>' >= 1"),
    "no MOTION": ("MOTION\n", "", 21, "unknown keyword 'Frames:'; expected MOTION"),
    "nothing after the hierarchy": (CHAIN[CHAIN.index("MOTION"):], "", 20,
                                    "the file ends after the hierarchy; expected MOTION, Frames: and Frame Time:"),
    "MOTION on a line with more": ("MOTION\n", "MOTION Frames: 2\n", 21, "MOTION not on a line of its own"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(MALFORMED))
def test_each_kind_of_malformed_file_names_the_file_the_line_and_what_was_expected(tmp_path, case):
    old, new, line, message = MALFORMED[case]
    assert CHAIN.count(old) >= 1
    path = tmp_path / "bad.bvh"
    path.write_text(CHAIN.replace(old, new, 1))
    with pytest.raises(BVHError) as err:
        read_bvh(path)
    text = str(err.value)
    assert text.startswith(f"{path}:{line}: ") and message in text and "; expected " in text, text
    assert "\n" not in text and isinstance(err.value, MotionDataError) and err.value.line == line


def test_a_missing_file_a_directory_and_a_fifo_are_named_and_never_opened_blocking(tmp_path):
    with pytest.raises(BVHError, match=r"nope\.bvh: cannot be read \(No such file or directory\)"):
        read_bvh(tmp_path / "nope.bvh")
    with pytest.raises(BVHError, match="is not a regular file; expected a BVH file"):
        read_bvh(tmp_path)
    fifo = tmp_path / "fifo.bvh"
    os.mkfifo(fifo)
    with time_limit(10.0), pytest.raises(BVHError, match=r"fifo\.bvh: is not a regular file"):
        read_bvh(fifo)
    latin = tmp_path / "latin.bvh"
    latin.write_bytes(CHAIN.replace("Ankle", "Kn\xf6chel").encode("latin-1"))
    assert read_bvh(latin).names[2] == "Kn\xf6chel"


def test_write_bvh_refuses_what_it_cannot_write(tmp_path):
    names, parents, offsets, orders, angles, root = random_rig(np.random.default_rng(3), frames=2)
    with pytest.raises(ValueError, match="names must be unique"):
        write_bvh(tmp_path / "x.bvh", ["a b", *names[1:]], parents, offsets, angles, orders, root, 30)
    with pytest.raises(ValueError, match=r"parents must have 0 <= parents\[j\] < j"):
        write_bvh(tmp_path / "x.bvh", names, [-1, 2, *parents[2:]], offsets, angles, orders, root, 30)
    with pytest.raises(ValueError, match="fps must be positive"):
        write_bvh(tmp_path / "x.bvh", names, parents, offsets, angles, orders, root, 0)
    with pytest.raises(ValueError, match="rotation order 'XYX'"):
        write_bvh(tmp_path / "x.bvh", names, parents, offsets, angles, "XYX", root, 30)
    assert not (tmp_path / "x.bvh").exists()


# ---------------------------------------------------------------------- the fuzzer


FUZZ = settings(
    derandomize=True,
    database=None,
    max_examples=300,
    deadline=timedelta(seconds=5),  # far above an example (milliseconds); a hang is cut by time_limit
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
WORDS = ["HIERARCHY", "ROOT", "JOINT", "End", "Site", "OFFSET", "CHANNELS", "MOTION", "Frames:", "Frame", "Time:",
         "{", "}", "{ }", "0", "-1", "6", "3", "7", "1e999", "nan", "inf", "-0.0", "1.5e-3", "99999999999999999999",
         "Xposition", "Zrotation", "Wrotation", "Hips", "\x00", "\ufeff", "\u2028", "é", "1,5", "--1"]  # fmt: skip


def small_rig_text(seed: int, frames: int) -> str:
    rng = np.random.default_rng(seed)
    names, parents, offsets, orders, angles, root = random_rig(rng, frames=frames)
    keep = 5
    order = depth_first(parents[:keep])
    channels = [(*CHANNELS[:3], *(f"{a}rotation" for a in orders[0]))] + [
        tuple(f"{a}rotation" for a in orders[j]) for j in order[1:]
    ]
    motion = np.concatenate([root, angles[:, order].reshape(frames, -1)], axis=1).round(3)
    return bvh_text(
        [names[j] for j in order],
        [order.index(parents[j]) if parents[j] >= 0 else -1 for j in order],
        offsets[order].round(3),
        channels,
        motion,
    )


BASES = [CHAIN, small_rig_text(0, 4), small_rig_text(1, 30)]


@st.composite
def mutated_bvh(draw) -> str:
    """A valid file with 1-4 mutations of its words, lines or characters, in the hierarchy, in the
    MOTION block or anywhere."""
    text = draw(st.sampled_from(BASES))
    for _ in range(draw(st.integers(1, 4))):
        lines = text.split("\n")
        motion = next((i for i, line in enumerate(lines) if line == "MOTION"), len(lines) // 2)
        block = (motion, len(lines) - 1)  # MOTION, Frames:, Frame Time: and the frames
        region = draw(st.sampled_from([(1, max(motion - 1, 1)), block, block, (0, len(lines) - 1)]))
        at = draw(st.integers(min(region[0], len(lines) - 1), min(region[1], len(lines) - 1)))
        kind = draw(st.sampled_from(["word", "word", "number", "line", "line", "truncate", "insert"]))
        if kind in ("word", "number"):
            words = lines[at].split(" ")
            k = draw(st.integers(0, len(words) - 1))
            action = (
                "number" if kind == "number" else draw(st.sampled_from(["delete", "duplicate", "replace"]))
            )
            if action == "number":
                words[k] = draw(
                    st.sampled_from(["nan", "inf", "-inf", "NaN", "1e400", "", "0x1", "1.2.3", "1e308"])
                )
            elif action == "delete":
                del words[k]
            elif action == "duplicate":
                words.insert(k, words[k])
            else:
                words[k] = draw(st.one_of(st.sampled_from(WORDS), st.text(max_size=6)))
            lines[at] = " ".join(words)
        elif kind == "line":
            action = draw(st.sampled_from(["delete", "duplicate", "swap", "replace"]))
            if action == "delete":
                del lines[at]
            elif action == "duplicate":
                lines.insert(at, lines[at])
            elif action == "swap":
                other = draw(st.integers(0, len(lines) - 1))
                lines[at], lines[other] = lines[other], lines[at]
            else:
                lines[at] = draw(st.one_of(st.sampled_from(WORDS), st.text(max_size=20)))
        elif kind == "truncate":
            lines = [*lines[:at], lines[at][: draw(st.integers(0, len(lines[at])))]]
        else:
            k = draw(st.integers(0, len(lines[at])))
            lines[at] = lines[at][:k] + draw(st.text(max_size=12)) + lines[at][k:]
        text = "\n".join(lines)
    return text


@FUZZ
@given(text=mutated_bvh())
def test_fuzzed_bvh_text_reads_or_gives_a_bvh_error_naming_the_file(tmp_path, text):
    path = tmp_path / "fuzzed.bvh"
    path.write_bytes(text.encode("utf-8", "surrogatepass"))
    with time_limit():
        for read in (lambda: read_bvh(path), lambda: parse_bvh(text, path)):
            try:
                bvh = read()
            except BVHError as e:
                message = str(e)
                assert message.startswith(f"{path}") and "\n" not in message and "; expected " in message, (
                    message
                )
                continue
            frames, joints = len(bvh.motion), len(bvh.names)
            assert frames >= 1 and joints >= 1 and np.isfinite(bvh.motion).all()
            assert bvh.motion.shape[1] == sum(len(c) for c in bvh.channels) and bvh.frame_time > 0
            with np.errstate(all="ignore"):  # a fuzzed offset of 1e300 may overflow: not an error
                positions, rotations = forward_kinematics(bvh)
            assert positions.shape == (frames, joints, 3) and rotations.shape == (frames, joints, 3, 3)
