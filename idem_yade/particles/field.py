"""Signed distance fields of voxel masks, and their trilinear interpolation (paper §2.1.1).

Contract: every field here is in metres, **positive inside** the grain, stored on a
regular grid whose index ``(i, j, k)`` sits at the grid-frame point
``origin + voxel_size * (i, j, k)``. Points handed to the interpolation kernels are in
that grid frame, in metres.

The interpolation kernel :func:`trilinear` is numba-compiled; :func:`trilinear_numpy`
is its plain-numpy reference (the tests compare the two). A point outside the
interpolable box (the convex hull of the voxel centres) gets ``D = OUTSIDE`` (a large
negative number) and a zero gradient.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from scipy import ndimage

__all__ = [
    "OUTSIDE",
    "redistance",
    "signed_distance",
    "smooth",
    "trilinear",
    "trilinear_numpy",
    "trilinear_point",
]

#: Value returned for points outside the interpolable grid box (metres; "far outside").
OUTSIDE = -1.0e30
_UPPER = 1.0 + 1e-9


def _check_voxel_size(voxel_size):
    h = float(voxel_size)
    if not math.isfinite(h) or h <= 0.0:
        raise ValueError(f"voxel_size must be a finite positive length in metres, got {voxel_size!r}")
    return h


def signed_distance(mask, voxel_size, *, pad=3):
    """Signed Euclidean distance of a binary mask, positive inside (docs/design.md §3, step 2).

    ``D = EDT(inside) - EDT(outside)`` with a half-voxel correction, so that the zero
    level lies on the voxel faces between inside and outside voxels:
    an inside voxel next to the boundary has ``D = +h/2``, its outside neighbour ``-h/2``.

    Parameters
    ----------
    mask : (nx, ny, nz) array of bool
        The grain; True inside.
    voxel_size : float
        Edge of a voxel, m.
    pad : int, keyword-only
        Voxels of background added on every side first, so the field extends outside
        the grain.

    Returns
    -------
    D : (nx + 2 pad, ny + 2 pad, nz + 2 pad) float64 array
        Signed distance in metres; the padded grid's index ``(pad, pad, pad)`` is the
        input's ``(0, 0, 0)``.
    """
    mask = np.asarray(mask)
    if mask.ndim != 3:
        raise ValueError(f"mask must be 3-D, got shape {mask.shape}")
    if mask.dtype != bool:
        raise ValueError(f"mask must be a bool array, got dtype {mask.dtype}")
    if not mask.any():
        raise ValueError(f"mask of shape {mask.shape} is empty (no voxel is inside)")
    h = _check_voxel_size(voxel_size)
    if int(pad) < 0:
        raise ValueError(f"pad must be >= 0, got {pad!r}")
    m = np.pad(mask, int(pad), constant_values=False)
    if m.all():
        raise ValueError("mask has no background voxel; pad it (pad >= 1)")
    inside = ndimage.distance_transform_edt(m)
    outside = ndimage.distance_transform_edt(~m)
    d = np.where(m, inside - 0.5, 0.5 - outside)
    return d * h


def smooth(field, sigma, *, curvature_correction=False, voxel_size=None):
    """Gaussian smoothing of a field; ``sigma`` in voxels (0 returns a copy).

    The smoothed field is what contacts and surface nodes read (docs/design.md §3, step 3).

    Smoothing a distance field moves its zero level towards the concave side by about
    ``sigma²`` times the mean curvature: a sphere of radius R voxels shrinks by
    ``sigma²/R`` voxels. With ``curvature_correction=True`` one step of
    deconvolution removes that bias, ``D ← D_s − (sigma²/2) ΔD_s``, applied in a band
    ``|D_s| < 3 sigma`` voxels around the surface (tapered to zero over its outer two
    thirds), so deep and far-away values are left alone. The band is measured with
    ``voxel_size`` (the field's unit per voxel: pass the voxel size in metres for a
    field in metres); None takes the median gradient magnitude of the field. Given the
    voxel size, the whole operation is linear and odd in ``field``: the fields of two
    complementary masks (two fragments of one grain) stay exact negatives of each other
    near their common face, so the fragments' surfaces coincide there.
    """
    sigma = float(sigma)
    if not math.isfinite(sigma) or sigma < 0.0:
        raise ValueError(f"smoothing sigma must be finite and >= 0 voxels, got {sigma!r}")
    field = np.asarray(field, dtype=np.float64)
    if sigma == 0.0:
        return field.copy()
    out = ndimage.gaussian_filter(field, sigma, mode="nearest")
    if curvature_correction:
        # Strategy: the band is measured in the field's own unit per voxel (the median
        # gradient magnitude), so a field in metres and one in voxels behave alike.
        if voxel_size is None:
            unit = float(np.median(np.sqrt(sum(g * g for g in np.gradient(out)))))
        else:
            unit = _check_voxel_size(voxel_size)
        if unit > 0.0:
            weight = np.clip((3.0 * sigma - np.abs(out) / unit) / (2.0 * sigma), 0.0, 1.0)
            out = out - 0.5 * sigma * sigma * ndimage.laplace(out, mode="nearest") * weight
    return out


def redistance(field, voxel_size, *, band=1.0):
    """The field divided by its median gradient magnitude near the surface: a distance with ``|∇D|`` ≈ 1 there.

    Smoothing a voxel field lowers its gradient to about 0.9 near the surface and a few
    voxels deep (the staircase's faces point different ways, and their mean is shorter
    than one), so the smoothed field reads a depth about 10 % short (docs/design.md §4). This
    returns ``D / G₀``, ``G₀`` the median of ``|∇D|`` (central differences) over the grid
    points within ``band`` voxels of the surface (``|D| < band h``). One number per
    field: the zero level, and with it the surface nodes, stay exactly where they are,
    and two fragments whose fields meet at a common face still touch there with no
    overlap (a gradient corrected point by point moves the trilinear zero level by up to
    a percent of a voxel, which a fracture face's hundreds of nodes turn into springs).

    Measured (0.75 mm sphere and angular grain, σ = 1 voxel, 24–96 voxels): the trilinear
    gradient of the result at the surface nodes is 1.007–1.012 on average, sd 2.4–3.4 %
    (the smoothed field's is 0.90–0.91); the depth read 2–20 µm into the sphere is
    0.997–1.016 of the geometric depth (the smoothed field's, 0.90–0.92).

    Parameters
    ----------
    field : (nx, ny, nz) float array
        Signed distance, m, positive inside (e.g. :attr:`ImageParticle.field`).
    voxel_size : float
        Grid spacing h, m.
    band : float, keyword-only
        Half-width in voxels (> 0) of the band around the surface whose median gradient
        divides the field.

    Returns
    -------
    (nx, ny, nz) float64 array, m.
    """
    h = _check_voxel_size(voxel_size)
    field = np.asarray(field, dtype=np.float64)
    if field.ndim != 3 or min(field.shape) < 2:
        raise ValueError(f"field must be 3-D with at least 2 points per axis, got shape {field.shape}")
    if not math.isfinite(float(band)) or float(band) <= 0.0:
        raise ValueError(f"band must be a finite positive number of voxels, got {band!r}")
    near = np.abs(field) < float(band) * h
    if not np.any(near):
        return field.copy()
    grad = np.sqrt(sum(g[near] ** 2 for g in np.gradient(field, h)))
    base = float(np.median(grad))
    if not math.isfinite(base) or base <= 0.0:
        return field.copy()
    return field / base


# ---------------------------------------------------------------------------------------
# numba kernel
# ---------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def trilinear_point(field, ox, oy, oz, inv_h, x, y, z):
    """Value and gradient at one grid-frame point (m); see :func:`trilinear`.

    Returns ``(D, dDx, dDy, dDz)``; ``(OUTSIDE, 0, 0, 0)`` outside the grid box.
    """
    nx, ny, nz = field.shape
    fx = (x - ox) * inv_h
    fy = (y - oy) * inv_h
    fz = (z - oz) * inv_h
    # Strategy: the cell is floor(f), clamped so that the top face of the grid belongs
    # to the last cell; points beyond the box are rejected before any load.
    # (a relative 1e-9 of slack on the upper faces absorbs rounding of origin + h (n - 1))
    if not (fx >= 0.0 and fy >= 0.0 and fz >= 0.0 and fx <= (nx - 1) * _UPPER and fy <= (ny - 1) * _UPPER and fz <= (nz - 1) * _UPPER):
        return OUTSIDE, 0.0, 0.0, 0.0
    i = min(int(fx), nx - 2)
    j = min(int(fy), ny - 2)
    k = min(int(fz), nz - 2)
    tx = fx - i
    ty = fy - j
    tz = fz - k
    c000 = field[i, j, k]
    c001 = field[i, j, k + 1]
    c010 = field[i, j + 1, k]
    c011 = field[i, j + 1, k + 1]
    c100 = field[i + 1, j, k]
    c101 = field[i + 1, j, k + 1]
    c110 = field[i + 1, j + 1, k]
    c111 = field[i + 1, j + 1, k + 1]
    # interpolate along z first
    c00 = c000 + tz * (c001 - c000)
    c01 = c010 + tz * (c011 - c010)
    c10 = c100 + tz * (c101 - c100)
    c11 = c110 + tz * (c111 - c110)
    c0 = c00 + ty * (c01 - c00)
    c1 = c10 + ty * (c11 - c10)
    value = c0 + tx * (c1 - c0)
    gx = (c1 - c0) * inv_h
    gy = ((c01 - c00) + tx * ((c11 - c10) - (c01 - c00))) * inv_h
    dz00 = c001 - c000
    dz01 = c011 - c010
    dz10 = c101 - c100
    dz11 = c111 - c110
    dz0 = dz00 + ty * (dz01 - dz00)
    dz1 = dz10 + ty * (dz11 - dz10)
    gz = (dz0 + tx * (dz1 - dz0)) * inv_h
    return value, gx, gy, gz


@numba.njit(cache=True)
def _trilinear_kernel(field, origin, inv_h, points, values, grads):
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    for n in range(points.shape[0]):
        v, gx, gy, gz = trilinear_point(field, ox, oy, oz, inv_h, points[n, 0], points[n, 1], points[n, 2])
        values[n] = v
        grads[n, 0] = gx
        grads[n, 1] = gy
        grads[n, 2] = gz


def _check_query(field, origin, voxel_size, points):
    field = np.asarray(field)
    if field.ndim != 3 or min(field.shape) < 2:
        raise ValueError(f"field must be 3-D with at least 2 points per axis, got shape {field.shape}")
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    h = _check_voxel_size(voxel_size)
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    return np.ascontiguousarray(field, dtype=np.float64), origin, h, np.ascontiguousarray(points)


def trilinear(field, origin, voxel_size, points):
    """Trilinear value and gradient of a grid field at points (numba kernel).

    Parameters
    ----------
    field : (nx, ny, nz) float array
        Field values at the grid nodes (metres for a distance field).
    origin : (3,) float
        Grid-frame position of index (0, 0, 0), m.
    voxel_size : float
        Grid spacing, m.
    points : (N, 3) float array
        Query points in the grid frame, m.

    Returns
    -------
    values : (N,) float64
        Interpolated field; :data:`OUTSIDE` outside the grid box.
    grads : (N, 3) float64
        Exact gradient of the trilinear interpolant (field units per metre); zero outside.
    """
    field, origin, h, points = _check_query(field, origin, voxel_size, points)
    values = np.empty(points.shape[0])
    grads = np.empty((points.shape[0], 3))
    _trilinear_kernel(field, origin, 1.0 / h, points, values, grads)
    return values, grads


def trilinear_numpy(field, origin, voxel_size, points):
    """Plain-numpy reference of :func:`trilinear` (same arguments, same results)."""
    field, origin, h, points = _check_query(field, origin, voxel_size, points)
    shape = np.array(field.shape)
    f = (points - origin) / h
    inside = np.all((f >= 0.0) & (f <= (shape - 1) * _UPPER), axis=1)
    idx = np.minimum(np.floor(np.where(inside[:, None], f, 0.0)).astype(np.int64), shape - 2)
    t = np.where(inside[:, None], f, 0.0) - idx
    i, j, k = idx.T
    tx, ty, tz = t.T
    c = np.empty((points.shape[0], 2, 2, 2))
    for a in (0, 1):
        for b in (0, 1):
            for d in (0, 1):
                c[:, a, b, d] = field[i + a, j + b, k + d]
    wx = np.stack([1.0 - tx, tx], axis=1)
    wy = np.stack([1.0 - ty, ty], axis=1)
    wz = np.stack([1.0 - tz, tz], axis=1)
    dw = np.array([-1.0, 1.0])
    values = np.einsum("nabc,na,nb,nc->n", c, wx, wy, wz)
    gx = np.einsum("nabc,a,nb,nc->n", c, dw, wy, wz) / h
    gy = np.einsum("nabc,na,b,nc->n", c, wx, dw, wz) / h
    gz = np.einsum("nabc,na,nb,c->n", c, wx, wy, dw) / h
    grads = np.stack([gx, gy, gz], axis=1)
    values = np.where(inside, values, OUTSIDE)
    grads[~inside] = 0.0
    return values, grads
