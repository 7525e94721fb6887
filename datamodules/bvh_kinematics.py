"""Rotations and forward kinematics for BVH motion: Euler angles <-> rotation matrices in the six
rotation orders, and global joint positions and rotations of a parsed BVH, vectorised over frames.

The convention is the common one of BVH readers: a joint's local transform is the translation
(OFFSET + its position channels) then its rotation channels composed in the order listed
(intrinsic: the first listed is the outermost), and global = parent's global * local. The
public names are also importable from `datamodules.bvh`.
"""

from __future__ import annotations

import numpy as np

ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


def _axis(letter: str) -> tuple[int, int, int]:
    """The axis of X, Y or Z and the two after it in cyclic order (X: 0, 1, 2; Y: 1, 2, 0; Z: 2, 0, 1)."""
    a = "XYZ".index(letter.upper())
    return a, (a + 1) % 3, (a + 2) % 3


def check_order(order: str) -> str:
    if not isinstance(order, str) or order.upper() not in ORDERS:
        raise ValueError(f"rotation order {order!r}; expected one of {', '.join(ORDERS)}")
    return order.upper()


def euler_to_matrix(degrees: np.ndarray, order: str) -> np.ndarray:
    """(..., 3) angles in degrees about the axes of `order` ("ZXY") -> (..., 3, 3), R = R_Z R_X R_Y."""
    radians = np.radians(np.asarray(degrees, dtype=np.float64))
    result = None
    for k, letter in enumerate(check_order(order)):
        a, b, c = _axis(letter)
        cos, sin = np.cos(radians[..., k]), np.sin(radians[..., k])
        m = np.zeros((*radians.shape[:-1], 3, 3))
        m[..., a, a] = 1.0
        m[..., b, b] = m[..., c, c] = cos
        m[..., b, c], m[..., c, b] = -sin, sin
        result = m if result is None else result @ m
    return result


def rotations_to_euler(matrices: np.ndarray, order: str) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) degrees in `order`, the inverse of euler_to_matrix for
    the middle angle within (-90, 90) and the others within (-180, 180]."""
    m = np.asarray(matrices, dtype=np.float64)
    i, j, k = ("XYZ".index(c) for c in check_order(order))
    s = 1.0 if (j - i) % 3 == 1 else -1.0  # an even permutation of XYZ, or an odd one
    cos_middle = np.hypot(m[..., i, i], m[..., i, j])
    middle = np.arctan2(s * m[..., i, k], cos_middle)
    locked = cos_middle < 1e-9  # the middle angle at +-90 degrees: the outer two turn about one axis
    first = np.arctan2(
        np.where(locked, s * m[..., k, j], -s * m[..., j, k]), np.where(locked, m[..., j, j], m[..., k, k])
    )
    last = np.where(locked, 0.0, np.arctan2(-s * m[..., i, j], m[..., i, i]))
    return np.degrees(np.stack([first, middle, last], axis=-1))


def forward_kinematics(bvh) -> tuple[np.ndarray, np.ndarray]:
    """Global joint positions (T, J, 3) in file units and rotation matrices (T, J, 3, 3), float64, of
    a `datamodules.bvh.BVH` (its names, parents, offsets, channels and motion).

    Vectorised over frames: a joint's global rotation is its parent's with each of its rotation
    channels applied in turn, as a rotation of two of the matrix's columns (no 3x3 products)."""
    motion = np.asarray(bvh.motion, dtype=np.float64)
    frames, joints = len(motion), len(bvh.names)
    positions = np.empty((joints, frames, 3))
    columns = np.empty((joints, 3, frames, 3))  # columns[j, c]: column c of joint j's global rotation
    identity = [np.broadcast_to(e, (frames, 3)) for e in np.eye(3)]
    start = 0
    for j, channels in enumerate(bvh.channels):
        values = motion[:, start : start + len(channels)]
        start += len(channels)
        parent = int(bvh.parents[j])
        cols = identity if parent < 0 else list(columns[parent])
        translation = np.array(bvh.offsets[j], dtype=np.float64)
        moves = [(k, c) for k, c in enumerate(channels) if c.endswith("position")]
        if moves:
            translation = np.tile(translation, (frames, 1))
            for k, channel in moves:
                translation[:, _axis(channel[0])[0]] += values[:, k]
        moved = sum(cols[c] * translation[..., c, None] for c in range(3))
        positions[j] = moved if parent < 0 else positions[parent] + moved
        cols = list(cols)
        for k, channel in enumerate(channels):
            if channel.endswith("rotation"):
                _, b, c = _axis(channel[0])
                angle = np.radians(values[:, k, None])
                cos, sin = np.cos(angle), np.sin(angle)
                cols[b], cols[c] = cols[b] * cos + cols[c] * sin, cols[c] * cos - cols[b] * sin
        for c in range(3):
            columns[j, c] = cols[c]
    # views, not copies: a caller that needs the positions only (motion-rvq-prepare) pays nothing more
    return positions.transpose(1, 0, 2), columns.transpose(2, 0, 3, 1)  # [j, c, t, r] -> [t, j, r, c]
