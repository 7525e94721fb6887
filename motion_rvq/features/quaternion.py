"""Quaternions (w, x, y, z), rotation matrices and the 6D rotation, for numpy and torch alike.

Every function takes numpy arrays or torch tensors (not mixed) and returns the same kind; the
leading dims broadcast. Rotations act on column vectors: `rotate(q, v) == quat_to_matrix(q) @ v`.
The 6D rotation is the first two columns of the matrix, column 0 then column 1.
"""

from __future__ import annotations

from motion_rvq.features._array import Array, namespace

_EPS = 1e-12


def _components(q: Array) -> tuple[Array, Array, Array, Array]:
    return q[..., 0], q[..., 1], q[..., 2], q[..., 3]


def cross(a: Array, b: Array) -> Array:
    """Cross product of 3-vectors: (..., 3) x (..., 3) -> (..., 3)."""
    xp = namespace(a)
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return xp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def dot(a: Array, b: Array) -> Array:
    """Dot product over the last axis, kept: (..., n) . (..., n) -> (..., 1)."""
    return (a * b).sum(axis=-1, keepdims=True)


def normalize(v: Array) -> Array:
    """`v / |v|` over the last axis; zero vectors stay zero instead of becoming NaN."""
    xp = namespace(v)
    norm = xp.sqrt(dot(v, v))
    return v / xp.where(norm > _EPS, norm, 1.0)


def qmul(q: Array, r: Array) -> Array:
    """Hamilton product `q r` (apply r, then q): (..., 4) x (..., 4) -> (..., 4)."""
    xp = namespace(q)
    w0, x0, y0, z0 = _components(q)
    w1, x1, y1, z1 = _components(r)
    return xp.stack(
        [
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
        ],
        axis=-1,
    )


def qinv(q: Array) -> Array:
    """Inverse of a unit quaternion (its conjugate): negates x, y, z. (..., 4) -> (..., 4)."""
    xp = namespace(q)
    w, x, y, z = _components(q)
    return xp.stack([w, -x, -y, -z], axis=-1)


def qnormalize(q: Array) -> Array:
    """Unit quaternions: (..., 4) -> (..., 4)."""
    return normalize(q)


def qrot(q: Array, v: Array) -> Array:
    """Rotate 3-vectors by unit quaternions: v + 2w (u x v) + 2 u x (u x v), u = (x, y, z).

    q: (..., 4), v: (..., 3), broadcasting -> (..., 3).
    """
    w = q[..., :1]
    u = q[..., 1:]
    uv = cross(u, v)
    return v + 2 * (w * uv + cross(u, uv))


def qbetween(v0: Array, v1: Array) -> Array:
    """The shortest-arc unit quaternion that turns the direction of v0 onto that of v1.

    v0, v1: (..., 3) -> (..., 4), w >= 0. Opposite vectors give a half turn about an axis
    perpendicular to v0; a zero vector gives the identity.
    """
    xp = namespace(v0)
    w = xp.sqrt(dot(v0, v0) * dot(v1, v1)) + dot(v0, v1)
    q = xp.concatenate([w, cross(v0, v1)], axis=-1)
    norm = xp.sqrt(dot(q, q))
    return xp.where(norm > _EPS, q / xp.where(norm > _EPS, norm, 1.0), _half_turn_or_identity(v0, v1))


def _half_turn_or_identity(v0: Array, v1: Array) -> Array:
    """Fallback of `qbetween` where the arc is undefined: (..., 3) -> (..., 4)."""
    xp = namespace(v0)
    zero = 0 * v0[..., :1]
    axis = cross(v0, xp.concatenate([zero + 1, zero, zero], axis=-1))  # v0 x X
    axis_y = cross(v0, xp.concatenate([zero, zero + 1, zero], axis=-1))  # v0 x Y, if v0 is along X
    axis = normalize(xp.where(dot(axis, axis) > _EPS, axis, axis_y))
    half_turn = xp.concatenate([zero, axis], axis=-1)
    identity = xp.concatenate([zero + 1, zero, zero, zero], axis=-1)
    return xp.where(dot(v0, v1) < 0, half_turn, identity)


def quat_to_matrix(q: Array) -> Array:
    """Rotation matrices of quaternions (normalised on the way): (..., 4) -> (..., 3, 3)."""
    xp = namespace(q)
    w, x, y, z = _components(q)
    s = 2 / (q * q).sum(axis=-1)
    rows = [
        [1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
        [s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x)],
        [s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(row, axis=-1) for row in rows], axis=-2)


def matrix_to_quat(m: Array) -> Array:
    """Unit quaternions (w >= 0) of rotation matrices: (..., 3, 3) -> (..., 4).

    Each quaternion is read off from its largest component, which keeps the division stable.
    """
    xp = namespace(m)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2)
    squares = [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22]
    # 4 * (w, x, y, z) times the component each candidate is read from
    candidates = [
        [squares[0], m21 - m12, m02 - m20, m10 - m01],
        [m21 - m12, squares[1], m10 + m01, m02 + m20],
        [m02 - m20, m10 + m01, squares[2], m21 + m12],
        [m10 - m01, m02 + m20, m21 + m12, squares[3]],
    ]
    quats = [
        xp.stack(c, axis=-1) / (2 * xp.sqrt(xp.clip(s, _EPS, None)))[..., None]
        for c, s in zip(candidates, squares, strict=True)
    ]
    largest = xp.maximum(xp.maximum(squares[0], squares[1]), xp.maximum(squares[2], squares[3]))[..., None]
    q = quats[3]
    for s, candidate in zip(squares[2::-1], quats[2::-1], strict=True):
        q = xp.where(s[..., None] >= largest, candidate, q)
    q = normalize(q)
    return xp.where(q[..., :1] < 0, -q, q)


def matrix_to_rot6d(m: Array) -> Array:
    """The 6D rotation: first column then second column. (..., 3, 3) -> (..., 6)."""
    xp = namespace(m)
    return xp.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def rot6d_to_matrix(d6: Array) -> Array:
    """Rotation matrices from 6D rotations by Gram-Schmidt: (..., 6) -> (..., 3, 3)."""
    xp = namespace(d6)
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = normalize(a1)
    b2 = normalize(a2 - dot(b1, a2) * b1)
    b3 = cross(b1, b2)
    return xp.stack([b1, b2, b3], axis=-1)


def quat_to_rot6d(q: Array) -> Array:
    """The 6D rotation of quaternions: (..., 4) -> (..., 6)."""
    return matrix_to_rot6d(quat_to_matrix(q))


def yaw_quat(angle: Array) -> Array:
    """(cos a, 0, sin a, 0): a turn of 2a about +Y (HumanML3D stores the half angle a). (...) -> (..., 4)."""
    xp = namespace(angle)
    zero = 0 * angle
    return xp.stack([xp.cos(angle), zero, xp.sin(angle), zero], axis=-1)


def make_continuous(q: Array) -> Array:
    """Flip signs along time so consecutive quaternions have a non-negative dot product.

    q: (..., T, 4) -> (..., T, 4), the same rotations. A frame is flipped when an odd number of
    sign changes (negative dot products between the input's neighbours) lie before it.
    """
    xp = namespace(q)
    changes = (q[..., 1:, :] * q[..., :-1, :]).sum(axis=-1) < 0  # (..., T-1)
    flipped = xp.cumsum(1 * changes, axis=-1) % 2 == 1
    flipped = xp.concatenate([xp.zeros_like(flipped[..., :1]), flipped], axis=-1)[..., None]
    return xp.where(flipped, -q, q)
