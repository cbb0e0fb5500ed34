"""Unit quaternions and rotation matrices: pure, vectorised numpy kernels.

Conventions, used everywhere in posable:

- A quaternion is an array ``(..., 4)`` float64 ordered ``(w, x, y, z)`` (scalar first, as in
  the paper's Table 2 "4 DOFs" rotations), of unit norm, representing the rotation
  ``v -> q v q*`` (Hamilton product, right-handed, active rotation).
- ``q`` and ``-q`` are the same rotation. Functions that *produce* quaternions return the
  canonical one, ``w >= 0`` (a rotation by exactly 180 degrees, ``w == 0``, is left as computed).
- Rotation matrices are ``(..., 3, 3)`` and act on column vectors: ``v' = R @ v``.
- Angles are radians.

Every function broadcasts over leading dimensions.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def _as_quat(q: ArrayLike, name: str = "q") -> Array:
    arr = np.asarray(q, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 4:
        raise ValueError(f"{name}: expected quaternions of shape (..., 4), got {arr.shape}")
    return arr


def _as_vec(v: ArrayLike, name: str) -> Array:
    arr = np.asarray(v, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name}: expected vectors of shape (..., 3), got {arr.shape}")
    return arr


def cross3(a: Array, b: Array, axis: int = -1) -> Array:
    """``a x b`` of 3-vectors laid along ``axis`` of both (the other axes broadcast), e.g. ``(N, 3)`` rows, or
    ``(..., 3, N)`` columns with ``(..., 3, 1)``.

    The same products and differences as ``np.cross``, so the same bits, without its axis moves and copies, which
    made ``np.cross`` a large share of the solve's Jacobians (the solve's time with each: docs/results.md).
    """
    a0, a1, a2 = np.moveaxis(a, axis, 0)
    b0, b1, b2 = np.moveaxis(b, axis, 0)
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=axis)


def quat_canonical(q: ArrayLike) -> Array:
    """Normalise ``q (..., 4)`` to unit length and flip it to the hemisphere ``w >= 0``."""
    q = _as_quat(q)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0.0):
        raise ValueError("q: a zero quaternion is not a rotation")
    q = q / norm
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_from_axis_angle(axis: ArrayLike, angle: ArrayLike) -> Array:
    """Rotation by ``angle (...)`` radians about ``axis (..., 3)`` (right-hand rule) -> ``(..., 4)``.

    The axis need not be unit length; a zero axis is allowed only with a zero angle (identity).
    """
    axis = _as_vec(axis, "axis")
    angle = np.asarray(angle, dtype=np.float64)
    norm = np.linalg.norm(axis, axis=-1)
    if np.any((norm == 0.0) & (angle != 0.0)):
        raise ValueError("axis: a zero axis with a non-zero angle is not a rotation")
    unit = axis / np.where(norm == 0.0, 1.0, norm)[..., None]
    half = 0.5 * angle
    lead = np.broadcast_shapes(half.shape, unit.shape[:-1])
    w = np.broadcast_to(np.cos(half), lead)[..., None]
    xyz = np.broadcast_to(np.sin(half)[..., None] * unit, (*lead, 3))
    q = np.concatenate([w, xyz], axis=-1)
    return quat_canonical(q)


def quat_to_matrix(q: ArrayLike) -> Array:
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)`` (normalised first)."""
    q = _as_quat(q)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        axis=-1,
    )
    return m.reshape((*q.shape[:-1], 3, 3))


def matrix_to_quat(m: ArrayLike) -> Array:
    """Canonical quaternions ``(..., 4)`` of rotation matrices ``(..., 3, 3)``.

    Shepperd's method: the quaternion component of largest magnitude is recovered from the
    diagonal and the others from off-diagonal sums, so the result is accurate for every angle.
    """
    m = np.asarray(m, dtype=np.float64)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"m: expected matrices of shape (..., 3, 3), got {m.shape}")
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # 4 candidate (unnormalised) quaternions, each well-conditioned where its pivot is largest.
    cands = np.stack(
        [
            np.stack([1 + trace, m21 - m12, m02 - m20, m10 - m01], axis=-1),
            np.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], axis=-1),
            np.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], axis=-1),
            np.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], axis=-1),
        ],
        axis=-2,
    )
    pivot = np.argmax(np.stack([trace, m00, m11, m22], axis=-1), axis=-1)
    q = np.take_along_axis(cands, pivot[..., None, None], axis=-2)[..., 0, :]
    return quat_canonical(q)


def quat_multiply(q1: ArrayLike, q2: ArrayLike) -> Array:
    """Hamilton product ``q1 q2`` (rotate by ``q2`` first, then ``q1``), canonical, ``(..., 4)``."""
    a = _as_quat(q1, "q1")
    b = _as_quat(q2, "q2")
    return quat_canonical(hamilton_product(a, b))


def hamilton_product(a: ArrayLike, b: ArrayLike) -> Array:
    """Raw Hamilton product ``a b`` of ``(..., 4)`` arrays, not normalised and not sign-flipped.

    For quaternions that are not rotations, e.g. the dual part ``(1/2) t q`` of a dual quaternion;
    use :func:`quat_multiply` to compose rotations.
    """
    a = _as_quat(a, "a")
    b = _as_quat(b, "b")
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: ArrayLike) -> Array:
    """Conjugate ``(w, -x, -y, -z)``: the inverse rotation of a unit quaternion, ``(..., 4)``."""
    q = _as_quat(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: ArrayLike, v: ArrayLike) -> Array:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)`` -> ``(..., 3)``."""
    q = _as_quat(q)
    v = _as_vec(v, "v")
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_slerp(q1: ArrayLike, q2: ArrayLike, t: ArrayLike) -> Array:
    """Spherical linear interpolation from ``q1`` (t = 0) to ``q2`` (t = 1), canonical ``(..., 4)``.

    Takes the shorter arc (``q2`` is flipped to ``q1``'s hemisphere first), so the result moves
    at constant angular speed through the smaller relative rotation. ``t`` broadcasts against
    the leading dimensions; values outside [0, 1] extrapolate.
    """
    a = _as_quat(q1, "q1")
    b = _as_quat(q2, "q2")
    t = np.asarray(t, dtype=np.float64)[..., None]
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    theta = 2.0 * np.arctan2(np.linalg.norm(a - b, axis=-1, keepdims=True),
                             np.linalg.norm(a + b, axis=-1, keepdims=True))
    sin_theta = np.sin(theta)
    # Below ~1e-8 rad the sine ratio is 0/0: linear interpolation is exact to rounding there.
    small = sin_theta < 1e-8
    safe = np.where(small, 1.0, sin_theta)
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(small, t, np.sin(t * theta) / safe)
    return quat_canonical(wa * a + wb * b)


def great_arc_distance(q1: ArrayLike, q2: ArrayLike) -> Array:
    """Sign-invariant great-arc distance between rotations, radians in [0, pi/2], shape ``(...)``.

    Defined as ``arccos(|<q1, q2>|)``: the angle on the unit 3-sphere between ``q1`` and the
    nearer of ``q2`` and ``-q2``, so ``d(q1, q2) == d(q1, -q2)``. It equals **half** the angle
    of the relative rotation ``q1* q2`` (a 90 degree turn is at distance pi/4). Computed as
    ``2 atan2(|q1 - s q2|, |q1 + s q2|)`` with ``s = sign<q1, q2>``, which is accurate near 0,
    where ``arccos`` loses half the digits. Inputs are normalised first.
    """
    a = _as_quat(q1, "q1")
    b = _as_quat(q2, "q2")
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    a, b = np.broadcast_arrays(a, b)
    b = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0.0, -b, b)
    return 2.0 * np.arctan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))
