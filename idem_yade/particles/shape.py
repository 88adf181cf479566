"""Shape descriptors: each takes a 3-D boolean voxel mask and its voxel size (m), returns SI values.

The paper's four (§3, Eqs. 17-20), under the paper's names and by its definitions:

- ``elongation`` (Eq. 17): largest over smallest principal axis, L / S (>= 1);
- ``roughness`` (Eq. 18): surface area over volume, A / V (1/m);
- ``aspect_ratio`` (Eq. 19): longest over shortest side of the bounding box (>= 1);
- ``sphericity`` (Eq. 20): (36 pi V²)^(1/3) / A (<= 1, 1 for a ball);

and, under names of their own (not the paper's): ``elongation_li`` (L / I, the
elongation of Zingg's form diagram), ``flatness`` (I / S), ``convexity`` (volume over
convex-hull volume) and ``hull_area_ratio`` (area over convex-hull area, a measure of
surface texture). The paper's roughness has units: it is the specific surface, so a
smaller grain of the same form is "rougher" (a ball: 3 / R); that is why it rises as
grains break (its Fig. 21). :func:`describe` computes them all from one surface mesh;
the single-value functions are conveniences that each build what they need.

Conventions (shared by all functions):

- Surface: marching cubes (``skimage.measure.marching_cubes``, level 0.5) on the mask
  padded with background and smoothed by a Gaussian of ``sigma`` voxels (default
  :data:`DEFAULT_SIGMA`), which removes the staircase of the voxels: a ball 40 voxels
  across comes out 0.2 % below its area (+9 % on the raw mask). The price is that sharp
  edges are rounded over about a voxel (a cube 40 voxels across loses 4 % of its
  area, one 64 across 2.7 %). ``sigma=0`` uses the raw mask.
- Principal axes: from the second moments of the voxels (each voxel a solid cube), i.e.
  the principal moments of inertia. The equivalent ellipsoid - the solid ellipsoid with
  the same second moments - has semi-axes ``a >= b >= c`` = ``sqrt(5 lambda)`` of the
  covariance eigenvalues ``lambda``: long L = 2a, intermediate I = 2b, short S = 2c.
- Ratios that compare a body with itself (sphericity, convexity) use the volume
  enclosed by the surface mesh, so that they keep their bounds (<= 1) exactly; the
  reported ``volume`` is the voxel count times ``voxel_size**3``, and ``roughness`` is
  ``surface_area / volume`` of the reported values.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull
from skimage import measure

from .grains import require_mask

__all__ = [
    "ShapeDescriptors",
    "describe",
    "volume",
    "surface_area",
    "sphericity",
    "elongation",
    "roughness",
    "aspect_ratio",
    "elongation_li",
    "flatness",
    "convexity",
    "hull_area_ratio",
    "principal_semi_axes",
    "bounding_box_sides",
    "DEFAULT_SIGMA",
    "SCALAR_FIELDS",
]

#: Gaussian smoothing (voxels) of the mask before marching cubes.
DEFAULT_SIGMA = 1.0

# Principal moments closer than this (relative) are treated as equal: the principal
# axes are then not defined by the body and the bounding box is searched (aspect_ratio).
_DEGENERATE_RTOL = 0.02


@dataclass(frozen=True)
class ShapeDescriptors:
    """Shape of one grain; lengths in m, areas in m², volumes in m³.

    The paper's Eqs. 17-20 are ``elongation``, ``roughness``, ``aspect_ratio`` and
    ``sphericity``; the others are extra descriptors under names of their own.

    Attributes
    ----------
    volume : float
        Voxel count times ``voxel_size**3`` (m³).
    surface_area : float
        Area of the marching-cubes surface (m²).
    sphericity : float
        Eq. 20, ``(36 pi V²)^(1/3) / A`` with the volume enclosed by the mesh; 1 for a
        ball, < 1 otherwise.
    elongation : float
        Eq. 17, largest over smallest principal axis, L / S (>= 1).
    roughness : float
        Eq. 18, ``surface_area / volume`` (1/m): 3 / R for a ball of radius R.
    aspect_ratio : float
        Eq. 19, longest over shortest side of the bounding box aligned with the principal
        axes (>= 1).
    elongation_li : float
        Not the paper's: L / I, long over intermediate principal axis (>= 1).
    flatness : float
        Not the paper's: I / S, intermediate over short principal axis (>= 1).
    convexity : float
        Not the paper's: mesh volume over convex-hull volume, in (0, 1] (1 if convex).
    hull_area_ratio : float
        Not the paper's: surface area over the area of its convex hull; 1 for a convex
        body (to about 0.5 % from the mesh), above 1 for a dented or textured surface.
    principal_axes : ndarray, shape (3,)
        Equivalent-ellipsoid axis lengths L >= I >= S (full lengths, m).
    box_sides : ndarray, shape (3,)
        Sides of the principal-axis bounding box, longest first (m).
    """

    volume: float
    surface_area: float
    sphericity: float
    elongation: float
    roughness: float
    aspect_ratio: float
    elongation_li: float
    flatness: float
    convexity: float
    hull_area_ratio: float
    principal_axes: np.ndarray
    box_sides: np.ndarray

    def as_dict(self):
        """The descriptors as a plain dict of floats (``principal_axes``, ``box_sides`` as lists)."""
        d = {}
        for f in fields(self):
            v = getattr(self, f.name)
            d[f.name] = [float(x) for x in v] if isinstance(v, np.ndarray) else float(v)
        return d


#: Names of the scalar descriptors of :class:`ShapeDescriptors`, in field order.
SCALAR_FIELDS = tuple(f.name for f in fields(ShapeDescriptors) if f.name not in ("principal_axes", "box_sides"))


# ---------------------------------------------------------------------------
# checks and shared intermediates (voxel units)
# ---------------------------------------------------------------------------

def _check(mask, voxel_size):
    m = require_mask(mask)
    if isinstance(voxel_size, bool) or not isinstance(voxel_size, numbers.Real):
        raise TypeError(f"voxel_size must be a real number (m), got {voxel_size!r}")
    h = float(voxel_size)
    if not math.isfinite(h) or h <= 0.0:
        raise ValueError(f"voxel_size must be finite and > 0 (m), got {voxel_size!r}")
    return m, h


def _check_sigma(sigma):
    sigma = float(sigma)
    if not (math.isfinite(sigma) and sigma >= 0.0):
        raise ValueError(f"sigma must be finite and >= 0 voxels, got {sigma!r}")
    return sigma


class _Mesh:
    """Marching-cubes surface of a mask, in voxel units, with its convex hull."""

    def __init__(self, mask, sigma):
        pad = int(math.ceil(4.0 * sigma)) + 2
        field = np.pad(mask, pad).astype(np.float32)
        # a grain thinner than the smoothing (a small fragment) is smoothed less, as
        # ImageParticle does, instead of vanishing
        while sigma > 0.0:
            smoothed = ndimage.gaussian_filter(field, sigma, mode="constant", cval=0.0)
            if smoothed.max() > 0.5:
                field = smoothed
                break
            sigma = sigma / 2.0 if sigma > 0.2 else 0.0
        self.sigma = sigma
        if field.max() <= 0.5:
            raise ValueError(
                f"mask of {int(mask.sum())} voxels vanishes when smoothed with "
                f"sigma={sigma!r}; use a smaller sigma"
            )
        verts, faces, _, _ = measure.marching_cubes(field, level=0.5)
        self.verts = verts.astype(float) - pad
        self.faces = faces
        self.area = float(measure.mesh_surface_area(self.verts, faces))
        tri = self.verts[faces]
        # Divergence theorem: V = sum over triangles of v0 . (v1 x v2) / 6.
        self.volume = abs(float(np.einsum(
            "ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0)
        self._hull = None

    @property
    def hull(self):
        if self._hull is None:
            self._hull = ConvexHull(self.verts)
        return self._hull


def _moments(mask):
    """Centroid and covariance (voxel units) of the mask as a union of unit cubes."""
    idx = np.argwhere(mask).astype(float)
    c = idx.mean(axis=0)
    x = idx - c
    # Each voxel is a unit cube: its own second moment adds 1/12 per axis.
    cov = x.T @ x / len(idx) + np.eye(3) / 12.0
    return c, cov


def _principal(mask):
    """Equivalent-ellipsoid semi-axes a >= b >= c (voxels) and axes (columns)."""
    _, cov = _moments(mask)
    lam, vec = np.linalg.eigh(cov)
    order = np.argsort(lam)[::-1]
    lam, vec = lam[order], vec[:, order]
    return np.sqrt(5.0 * np.clip(lam, 0.0, None)), vec


def _min_rect_2d(points):
    """Smallest-area rectangle around 2-D points (rotating calipers): area, axes (2x2)."""
    hull = ConvexHull(points)
    p = points[hull.vertices]
    edges = np.roll(p, -1, axis=0) - p
    angles = np.unique(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), math.pi / 2.0))
    u = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (m, 2)
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    pu, pv = p @ u.T, p @ v.T
    areas = np.ptp(pu, axis=0) * np.ptp(pv, axis=0)
    k = int(np.argmin(areas))
    return float(areas[k]), np.stack([u[k], v[k]], axis=1)


def _box_sides(points, axes):
    """Sides (sorted, descending) of the box around ``points`` along ``axes`` columns."""
    return np.sort(np.ptp(points @ axes, axis=0))[::-1]


def _bounding_box_sides(mesh, semi_axes, axes):
    """Sides of the principal-axis bounding box (voxels), searched where degenerate.

    Strategy: where two or three principal moments coincide (within
    ``_DEGENERATE_RTOL``) the principal axes are arbitrary within the degenerate
    subspace, so the box is the smallest-volume one among the principal frame and the
    frames with one face flush with a hull facet (the 25 largest facet planes) and the
    other two from the minimal rectangle of the projection (rotating calipers).
    """
    pts = mesh.verts[mesh.hull.vertices]
    best = _box_sides(pts, axes)
    lam = semi_axes ** 2
    gaps = (lam[:-1] - lam[1:]) / lam[0]
    if np.all(gaps > _DEGENERATE_RTOL):
        return best
    hull = mesh.hull
    normals = hull.equations[:, :3]
    tri = mesh.verts[hull.simplices]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    # Merge coplanar facets by rounded normal, largest total area first.
    keys = np.round(normals, 3)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    plane_area = np.bincount(inverse.ravel(), weights=areas, minlength=len(uniq))
    best_vol = float(np.prod(best))
    for k in np.argsort(plane_area)[::-1][:25]:
        n = uniq[k] / np.linalg.norm(uniq[k])
        helper = np.eye(3)[int(np.argmin(np.abs(n)))]
        e1 = np.cross(n, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        plane = np.stack([e1, e2], axis=1)
        area2, rot = _min_rect_2d(pts @ plane)
        vol = area2 * float(np.ptp(pts @ n))
        if vol < best_vol * (1.0 - 1e-9):
            frame = np.column_stack([n, plane @ rot])
            best, best_vol = _box_sides(pts, frame), vol
    return best


# ---------------------------------------------------------------------------
# public descriptors
# ---------------------------------------------------------------------------

def describe(mask, voxel_size, *, sigma=DEFAULT_SIGMA):
    """All shape descriptors of a grain mask from one surface mesh (Eqs. 17-20 and others).

    Parameters
    ----------
    mask : array_like of bool, shape (n0, n1, n2)
        Grain voxels (True inside); non-empty.
    voxel_size : float
        Edge of a voxel (m), > 0.
    sigma : float, optional
        Gaussian smoothing of the mask before marching cubes, in voxels (>= 0).

    Returns
    -------
    ShapeDescriptors
        Frozen dataclass; see its attributes for definitions and units.
    """
    m, h = _check(mask, voxel_size)
    mesh = _Mesh(m, _check_sigma(sigma))
    semi, axes = _principal(m)
    sides = _bounding_box_sides(mesh, semi, axes)
    hull = mesh.hull
    vol = float(np.count_nonzero(m)) * h ** 3
    area = mesh.area * h ** 2
    return ShapeDescriptors(
        volume=vol,
        surface_area=area,
        sphericity=_sphericity(mesh.volume, mesh.area),
        elongation=float(semi[0] / semi[2]),
        roughness=area / vol,
        aspect_ratio=float(sides[0] / sides[-1]),
        elongation_li=float(semi[0] / semi[1]),
        flatness=float(semi[1] / semi[2]),
        convexity=float(mesh.volume / hull.volume),
        hull_area_ratio=float(mesh.area / hull.area),
        principal_axes=2.0 * semi * h,
        box_sides=sides * h,
    )


def _sphericity(vol, area):
    return float(math.pi ** (1.0 / 3.0) * (6.0 * vol) ** (2.0 / 3.0) / area)


def volume(mask, voxel_size):
    """Grain volume (m³): voxel count times ``voxel_size**3``.

    Parameters
    ----------
    mask : array_like of bool, shape (n0, n1, n2)
    voxel_size : float
        Voxel edge (m).
    """
    m, h = _check(mask, voxel_size)
    return float(np.count_nonzero(m)) * h ** 3


def surface_area(mask, voxel_size, *, sigma=DEFAULT_SIGMA):
    """Grain surface area (m²): marching cubes at level 0.5 on the smoothed mask.

    Parameters
    ----------
    mask : array_like of bool, shape (n0, n1, n2)
    voxel_size : float
        Voxel edge (m).
    sigma : float, optional
        Gaussian smoothing before marching cubes (voxels); 0 for the raw mask, whose
        staircase surface overestimates smooth bodies' areas by several percent.
    """
    m, h = _check(mask, voxel_size)
    return _Mesh(m, _check_sigma(sigma)).area * h ** 2


def sphericity(mask, voxel_size, *, sigma=DEFAULT_SIGMA):
    """Sphericity, Eq. 20: ``(36 pi V²)^(1/3) / A`` (dimensionless, <= 1).

    ``V`` and ``A`` are the volume enclosed by and the area of the surface mesh (so
    that the isoperimetric bound holds exactly); 1 for a ball.
    """
    m, h = _check(mask, voxel_size)
    mesh = _Mesh(m, _check_sigma(sigma))
    return _sphericity(mesh.volume, mesh.area)


def principal_semi_axes(mask, voxel_size):
    """Equivalent-ellipsoid semi-axes ``a >= b >= c`` (m) and principal directions.

    The solid ellipsoid with the mask's second moments (its principal moments of
    inertia) has semi-axes ``sqrt(5 lambda)``, ``lambda`` the eigenvalues of the voxels'
    covariance (each voxel a solid cube).

    Returns
    -------
    semi_axes : ndarray, shape (3,)
        ``a >= b >= c`` in m.
    axes : ndarray, shape (3, 3)
        Unit directions in grid axes; column ``k`` goes with ``semi_axes[k]``.
    """
    m, h = _check(mask, voxel_size)
    semi, axes = _principal(m)
    return semi * h, axes


def elongation(mask, voxel_size):
    """Elongation, Eq. 17: largest over smallest principal axis, L / S (>= 1).

    The axes are those of the equivalent ellipsoid (the principal moments of inertia of
    the voxels, see :func:`principal_semi_axes`); independent of ``voxel_size``. For
    L / I (the elongation of Zingg's diagram) see :func:`elongation_li`.
    """
    m, _ = _check(mask, voxel_size)
    semi, _ = _principal(m)
    return float(semi[0] / semi[2])


def elongation_li(mask, voxel_size):
    """L / I, long over intermediate principal axis (>= 1); not the paper's Eq. 17.

    Axes as in :func:`elongation`; independent of ``voxel_size``.
    """
    m, _ = _check(mask, voxel_size)
    semi, _ = _principal(m)
    return float(semi[0] / semi[1])


def flatness(mask, voxel_size):
    """Flatness: I / S, intermediate over short principal axis (>= 1); not one of the paper's.

    Axes as in :func:`elongation`; independent of ``voxel_size``.
    """
    m, _ = _check(mask, voxel_size)
    semi, _ = _principal(m)
    return float(semi[1] / semi[2])


def bounding_box_sides(mask, voxel_size, *, sigma=DEFAULT_SIGMA):
    """Sides of the grain's oriented bounding box (m), longest first, shape (3,).

    The box is aligned with the principal axes of inertia and encloses the surface
    mesh. Where principal moments coincide within 2 % (cubes, balls, square prisms)
    those axes are arbitrary; the box is then the smallest-volume one among the
    principal frame and frames flush with the hull's largest facets.
    """
    m, h = _check(mask, voxel_size)
    mesh = _Mesh(m, _check_sigma(sigma))
    semi, axes = _principal(m)
    return _bounding_box_sides(mesh, semi, axes) * h


def aspect_ratio(mask, voxel_size, *, sigma=DEFAULT_SIGMA):
    """Aspect ratio, Eq. 19: longest over shortest side of the bounding box (>= 1).

    The box is :func:`bounding_box_sides`'s (principal axes, searched where the
    principal moments are degenerate); independent of ``voxel_size``.
    """
    sides = bounding_box_sides(mask, voxel_size, sigma=sigma)
    return float(sides[0] / sides[-1])


def roughness(mask, voxel_size, *, sigma=DEFAULT_SIGMA):
    """Roughness, Eq. 18: surface area over volume (1/m), ``A / V``.

    ``A`` is the marching-cubes area (:func:`surface_area`), ``V`` the voxel volume
    (:func:`volume`). It is the specific surface: 3 / R for a ball of radius R, so it
    grows as a grain breaks into smaller pieces as well as when its surface gets more
    irregular. For a dimensionless measure of texture see :func:`hull_area_ratio`.
    """
    m, h = _check(mask, voxel_size)
    mesh = _Mesh(m, _check_sigma(sigma))
    return mesh.area * h ** 2 / (float(np.count_nonzero(m)) * h ** 3)


def hull_area_ratio(mask, voxel_size, *, sigma=DEFAULT_SIGMA):
    """Surface area over the area of its convex hull (dimensionless); not the paper's Eq. 18.

    Both from the marching-cubes surface (hull of its vertices,
    ``scipy.spatial.ConvexHull``). It is 1 for a convex body (to about 0.5 %: the mesh
    of a voxelised body is not exactly convex, so values slightly below 1 occur) and
    grows with dents, pits and texture (a ball with 40 pits: 1.07). It measures surface
    texture, not form: a concave form whose hull bridges a wide notch can come out
    near or even below 1, which :func:`convexity` shows instead.
    """
    m, _ = _check(mask, voxel_size)
    mesh = _Mesh(m, _check_sigma(sigma))
    return float(mesh.area / mesh.hull.area)


def convexity(mask, voxel_size, *, sigma=DEFAULT_SIGMA):
    """Convexity: volume enclosed by the surface over its convex-hull volume (<= 1); not one of the paper's.

    Hull of the marching-cubes vertices (``scipy.spatial.ConvexHull``); 1 for a convex
    body.
    """
    m, _ = _check(mask, voxel_size)
    mesh = _Mesh(m, _check_sigma(sigma))
    return float(mesh.volume / mesh.hull.volume)
