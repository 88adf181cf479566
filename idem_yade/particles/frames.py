"""Rotations: unit quaternions ``(w, x, y, z)`` and rotation matrices, body → world.

Contract: a quaternion ``q = (w, x, y, z)`` is a unit quaternion that rotates **body**
vectors into the **world** frame, ``world = pos + R(q) @ body`` (the YADE convention,
``State.ori``). Every function accepts a single quaternion ``(4,)`` or a stack
``(..., 4)`` and returns the matching shape. The ``*_nb`` functions are numba kernels
(scalar, inlinable into other kernels) with the numpy functions as their references.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = [
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_multiply",
    "quat_conjugate",
    "quat_normalize",
    "quat_from_axis_angle",
    "quat_rotate",
    "quat_angle",
    "random_quat",
    "check_quat",
    "quat_to_matrix_nb",
    "quat_multiply_nb",
]


def check_quat(q, *, name="quat", tol=1e-6):
    """Return ``q`` as float64 ``(..., 4)``; ValueError for a wrong shape, NaN or a non-unit norm."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"{name} must have shape (..., 4) as (w, x, y, z), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{name} must be finite, got {q.tolist()}")
    norm = np.linalg.norm(q, axis=-1)
    bad = np.abs(norm - 1.0) > tol
    if np.any(bad):
        raise ValueError(
            f"{name} must be a unit quaternion (w, x, y, z); norm {np.atleast_1d(norm)[np.atleast_1d(bad)][0]!r}"
        )
    return q


def quat_normalize(q):
    """Unit quaternion(s) along ``q``; ValueError for a zero quaternion."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ValueError("cannot normalize a zero quaternion")
    return q / n


def quat_conjugate(q):
    """Inverse of unit quaternion(s): ``(w, -x, -y, -z)``."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(a, b):
    """Hamilton product ``a ⊗ b`` (rotation ``b`` first, then ``a``)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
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


def quat_to_matrix(q):
    """Rotation matrix ``R`` (``(..., 3, 3)``) of unit quaternion(s) ``(..., 4)``; world = R @ body."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    r[..., 0, 1] = 2.0 * (x * y - w * z)
    r[..., 0, 2] = 2.0 * (x * z + w * y)
    r[..., 1, 0] = 2.0 * (x * y + w * z)
    r[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    r[..., 1, 2] = 2.0 * (y * z - w * x)
    r[..., 2, 0] = 2.0 * (x * z - w * y)
    r[..., 2, 1] = 2.0 * (y * z + w * x)
    r[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return r


def matrix_to_quat(r):
    """Unit quaternion(s) ``(..., 4)`` with ``w >= 0`` of proper rotation matrices ``(..., 3, 3)``.

    Shepperd's method: the largest of the four squared components is taken from the
    diagonal, the others from off-diagonal sums, so no division by a small number.
    """
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must have shape (..., 3, 3), got {r.shape}")
    flat = r.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for n, m in enumerate(flat):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        cand = np.array([tr, m[0, 0], m[1, 1], m[2, 2]])
        k = int(np.argmax(cand))
        if k == 0:
            s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif k == 1:
            s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
            q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif k == 2:
            s = 2.0 * math.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 0.0))
            q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * math.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 0.0))
            q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        q = np.array(q)
        q /= np.linalg.norm(q)
        out[n] = q if q[0] >= 0.0 else -q
    return out.reshape(r.shape[:-2] + (4,))


def quat_from_axis_angle(axis, angle):
    """Quaternion of a rotation by ``angle`` (rad) about ``axis`` (any non-zero length)."""
    axis = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ValueError("rotation axis must be non-zero")
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis / n], axis=-1)


def quat_rotate(q, v):
    """Rotate vectors ``v`` (``(..., 3)``) from body to world by ``q``: ``R(q) @ v``."""
    return np.einsum("...ij,...j->...i", quat_to_matrix(q), np.asarray(v, dtype=np.float64))


def quat_angle(a, b):
    """Angle (rad, in [0, π]) of the rotation taking orientation ``a`` to ``b``."""
    dot = np.abs(np.sum(np.asarray(a, float) * np.asarray(b, float), axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def random_quat(rng, n=None):
    """Uniformly distributed unit quaternion(s) (``(4,)`` or ``(n, 4)``) from a numpy Generator."""
    q = rng.normal(size=(4,) if n is None else (n, 4))
    return quat_normalize(q)


# ---------------------------------------------------------------------------------------
# numba kernels (scalar; the numpy functions above are their references)
# ---------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def quat_to_matrix_nb(w, x, y, z, r):
    """Fill the (3, 3) array ``r`` with the rotation matrix of ``(w, x, y, z)`` (unit)."""
    r[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    r[0, 1] = 2.0 * (x * y - w * z)
    r[0, 2] = 2.0 * (x * z + w * y)
    r[1, 0] = 2.0 * (x * y + w * z)
    r[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    r[1, 2] = 2.0 * (y * z - w * x)
    r[2, 0] = 2.0 * (x * z - w * y)
    r[2, 1] = 2.0 * (y * z + w * x)
    r[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@numba.njit(cache=True, inline="always")
def quat_multiply_nb(aw, ax, ay, az, bw, bx, by, bz):
    """Hamilton product ``a ⊗ b`` of two quaternions given by components; returns a 4-tuple."""
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )
