"""Fracture surfaces of a loaded grain: contact coupling, Boussinesq field, inverted cost, Dijkstra path and fracture sheet (paper §2.2.1–2.2.2, Eqs. 13–14).

Contract: the functions here work on one particle's voxels in the particle's **grid
frame**, in metres (a :class:`GrainVoxels` holds the grain's voxels in the bounding box
of its mask). Voxel indices appear only where the algorithm is a voxel-graph one
(:func:`shortest_path`, :attr:`Path.voxels`) and say which grid they index. Every
parameter that sets a length is in metres, so the same grain under the same loads gives
the same fracture at any resolution; voxels enter only as resolvability floors. Nothing
here changes a particle. DESIGN.md §5 fixes how each step of the method is read:

1. :func:`couple_contacts` — the strongest contact paired with every other one whose
   force is at least a fraction of it.
2. :class:`Loads` — one point load per contact spot, moved inside the grain, with the
   radius of its patch.
3. :func:`boussinesq_field` — ``S(x) = Σ_c 3 Q_c cos θ_c / (2π r_c²)`` (Eq. 13) on the
   grain's voxels, r_c clipped below at the load's patch radius.
4. :func:`stress_cost` — the inverted stress on a logarithmic scale between the 1st and
   99th percentiles of S: ``C = ε + (ln S_hi − ln S)/(ln S_hi − ln S_lo)`` inside, not
   traversable outside (:func:`uniform_cost`: the geodesic reference).
5. :func:`fracture_path` — Dijkstra on the 26-connected voxel graph
   (:func:`shortest_path`; the edge weight from voxel a to its neighbour b is
   ``½ (C_a + C_b) |b − a|``, the rule of ``skimage.graph.MCP_Geometric``, which the
   tests compare it with), then :func:`refine_path`: the voxel path relaxed into the
   continuous curve of least ``∫ C ds`` from one load point to the other.
6. :func:`fracture_sheet` — the path as the spine of a height field ``w = h(u, v)``
   over the plane of lowest mean cost, grown outward by the cumulative-minimum
   recursion (Eq. 14) and smoothed; it separates the grain into the sides ``w ≥ h``
   and ``w < h``.

The kernels (numba) and their plain-numpy references are in the private
``_fracture_kernel`` module. A picture of the steps on a grain: ``idem-yade demo
out.png`` or ``python3 -m idem_yade.breakage --demo out.png``
(:mod:`idem_yade.results.fracture_demo`).
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from . import _fracture_kernel as _k

__all__ = [
    "GrainVoxels",
    "Loads",
    "Path",
    "Sheet",
    "couple_contacts",
    "boussinesq_field",
    "boussinesq_field_numpy",
    "stress_cost",
    "uniform_cost",
    "cost_range",
    "cost_box",
    "Cost",
    "snap_to_grain",
    "shortest_path",
    "refine_path",
    "fracture_path",
    "plane_costs",
    "best_angle",
    "fracture_sheet",
]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------
# the grain's voxels and its loads
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GrainVoxels:
    """A particle's voxels, cropped to their bounding box with a one-voxel margin.

    Attributes
    ----------
    mask : (bx, by, bz) bool
        The grain inside the box; every face of the box is background.
    lo : (3,) int
        Index in ``particle.mask`` of the box's index (0, 0, 0).
    index : (n, 3) int64
        Box indices of the grain's voxels (C order of ``mask``).
    points : (n, 3) float64
        Their centres in the particle's grid frame, m.
    origin : (3,) float64
        Grid-frame position of the box's index (0, 0, 0), m.
    voxel_size : float
        m.
    """

    mask: np.ndarray
    lo: np.ndarray
    index: np.ndarray
    points: np.ndarray
    origin: np.ndarray
    voxel_size: float

    @classmethod
    def from_particle(cls, particle):
        """Crop ``particle.mask`` (an :class:`~idem_yade.particles.particle.ImageParticle`) to its grain."""
        return cls.from_mask(particle.mask, particle.voxel_size, origin=particle.field_origin)

    @classmethod
    def from_mask(cls, mask, voxel_size, *, origin=(0.0, 0.0, 0.0)):
        """Crop a bool grid whose index (0, 0, 0) sits at grid-frame ``origin`` (m)."""
        m = np.asarray(mask)
        if m.ndim != 3 or m.dtype != bool:
            raise ValueError(f"mask must be a 3-D bool array, got shape {m.shape} dtype {m.dtype}")
        if not m.any():
            raise ValueError(f"mask of shape {m.shape} is empty")
        h = float(voxel_size)
        nz = np.nonzero(m)
        lo = np.array([a.min() for a in nz]) - 1
        hi = np.array([a.max() for a in nz]) + 2
        # Strategy: pad first when the grain touches the border, so the margin always exists.
        pad_lo = np.maximum(-lo, 0)
        pad_hi = np.maximum(hi - np.array(m.shape), 0)
        if pad_lo.any() or pad_hi.any():
            m = np.pad(m, list(zip(pad_lo, pad_hi)))
        box = m[tuple(slice(lo[a] + pad_lo[a], hi[a] + pad_lo[a]) for a in range(3))]
        box = np.ascontiguousarray(box)
        box.flags.writeable = False
        index = np.argwhere(box)
        o = np.asarray(origin, dtype=np.float64).reshape(3) + h * lo
        points = o + h * index
        return cls(mask=box, lo=lo, index=index, points=points, origin=o, voxel_size=h)

    @property
    def n_voxels(self):
        return int(self.index.shape[0])

    def to_index(self, points_grid):
        """Grid-frame points (m) → fractional box indices."""
        return (np.asarray(points_grid, dtype=np.float64) - self.origin) / self.voxel_size

    def to_grid(self, index):
        """Box indices (fractional allowed) → grid-frame points (m)."""
        return self.origin + self.voxel_size * np.asarray(index, dtype=np.float64)

    @functools.cached_property
    def mask_f(self):
        """(bx, by, bz) float64: 1.0 on the grain's voxels, 0.0 outside (read-only)."""
        m = self.mask.astype(np.float64)
        m.flags.writeable = False
        return m

    def contains(self, points_grid):
        """(N,) bool: whether grid-frame points (m) lie inside the voxel grain.

        Inside means the trilinear interpolation of the mask (1 in a grain voxel, 0
        outside) is at least ½ there: the voxel surface, with no tie on a voxel's face.
        """
        f = self.to_index(np.asarray(points_grid, dtype=np.float64).reshape(-1, 3))
        m = ndimage.map_coordinates(self.mask_f, f.T, order=1, mode="constant", cval=0.0)
        return m >= 0.5

    def scatter(self, values, fill=0.0):
        """Per-voxel values (n,) → box-shaped array with ``fill`` outside the grain."""
        out = np.full(self.mask.shape, fill, dtype=np.float64)
        out[self.mask] = values
        return out


@dataclass(frozen=True)
class Loads:
    """The point loads on a grain, one per contact spot, each inside the grain (grid frame).

    Attributes
    ----------
    points : (C, 3) float64
        Load points, grid frame, m, each inside the grain (:meth:`GrainVoxels.contains`):
        a contact point outside is moved along its force (into the grain) until it is
        inside, by at most 4 voxels, else to the nearest grain voxel's centre.
    forces : (C, 3) float64
        Force on the grain at each point, N.
    radii : (C,) float64
        Radius of each load's contact patch, m, at least one voxel: Eq. 13's r is
        clipped below at it.
    moved : (C,) float64
        How far each point was moved to bring it inside, m.
    floor_bound : (C,) bool
        Whether the one-voxel floor of the radius bound (the given radius was smaller).
    """

    points: np.ndarray
    forces: np.ndarray
    radii: np.ndarray
    moved: np.ndarray
    floor_bound: np.ndarray

    @property
    def n(self):
        return int(self.points.shape[0])

    @classmethod
    def inside(cls, grain, points, forces, radii=None):
        """Loads at grid-frame ``points`` (m) with ``forces`` (N), moved into ``grain``.

        Parameters
        ----------
        grain : GrainVoxels
        points, forces : (C, 3) float
            Contact points (grid frame, m) and the forces on the grain there (N).
        radii : (C,) float, float or None
            Patch radius of each contact, m; None → one voxel. Values below one voxel
            are raised to it (the field cannot resolve a smaller patch).
        """
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        f = np.ascontiguousarray(forces, dtype=np.float64).reshape(-1, 3)
        if f.shape != pts.shape:
            raise ValueError(f"forces must have the shape of points {pts.shape}, got {f.shape}")
        if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(f))):
            raise ValueError("load points and forces must be finite")
        h = grain.voxel_size
        if radii is None:
            r = np.full(pts.shape[0], h)
        else:
            r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (pts.shape[0],)).copy()
            if not np.all(np.isfinite(r)) or np.any(r < 0.0):
                raise ValueError(f"patch radii must be finite and >= 0 (m), got {np.asarray(radii).tolist()!r}")
        floor = r < h
        r = np.maximum(r, h)
        moved_pts = pts.copy()
        out = ~grain.contains(pts)
        if out.any():
            # Strategy: march each outside point along its force (the direction it pushes
            # into the grain; toward the centroid for a zero force) in tenths of a voxel,
            # up to 4 voxels; one still outside goes to the nearest grain voxel's centre.
            centre = grain.points.mean(axis=0)
            for n in np.flatnonzero(out):
                q = np.linalg.norm(f[n])
                d = f[n] / q if q > 0.0 else centre - pts[n]
                d = d / max(np.linalg.norm(d), 1e-300)
                trial = pts[n] + h * np.arange(1, 41)[:, None] * 0.1 * d
                hit = np.flatnonzero(grain.contains(trial))
                moved_pts[n] = trial[hit[0]] if hit.size else grain.to_grid(snap_to_grain(grain, pts[n:n + 1]))[0]
        moved = np.linalg.norm(moved_pts - pts, axis=1)
        if floor.any():
            log.debug("patch radius raised to one voxel (%.3g m) for %d of %d loads", h, int(floor.sum()), len(r))
        return cls(points=moved_pts, forces=f, radii=r, moved=moved, floor_bound=floor)

    def subset(self, index):
        """The loads ``index`` (a sequence of ints) as a new :class:`Loads`."""
        i = np.asarray(index, dtype=np.int64)
        return Loads(points=self.points[i], forces=self.forces[i], radii=self.radii[i], moved=self.moved[i],
                     floor_bound=self.floor_bound[i])


@dataclass(frozen=True)
class Path:
    """A fracture path between two loads.

    Attributes
    ----------
    voxels : (N, 3) int64
        The Dijkstra path: indices into the particle's ``mask`` grid, from the first
        load's voxel to the second's.
    points : (M, 3) float64
        The path relaxed into a continuous curve (:func:`refine_path`), from the first
        load point to the second, spaced about a voxel apart; grid frame, m. This is
        the sheet's spine.
    cost : float
        Dijkstra cost of ``voxels``: sum of ``½ (C_a + C_b) |b − a|`` (lengths in voxels).
    energy : float
        ``∫ C ds`` along ``points`` (trapezoid rule, ds in voxels); at most the voxel
        path's.
    """

    voxels: np.ndarray
    points: np.ndarray
    cost: float
    energy: float


@dataclass(frozen=True)
class Sheet:
    """A fracture sheet: the height field ``w = h(u, v)`` over a plane (grid frame, m).

    A point x has local coordinates ``(u, v, w) = frame.T @ (x − origin)``; it lies on
    the ``+`` side when ``w ≥ h(u, v)`` (bilinear in u and v; clamped at the edges of
    the grid, which covers the whole grain).

    Attributes
    ----------
    origin : (3,) float64
        Grid-frame point with (u, v, w) = 0 (the first load point), m.
    frame : (3, 3) float64
        Columns e1 (first load → second), e2, e3 (normal of the plane), right-handed.
    u, v : (nu,), (nv,) float64
        Coordinates of the height field's nodes, m (spacing one voxel).
    height : (nu, nv) float64
        h at the nodes, m.
    inside : (nu, nv) bool
        Whether the sheet's node lies inside the grain (the part that matters).
    angle : float
        The chosen orientation of e3 about e1, rad (among ``n_angles`` in [0, π)).
    mean_cost : float
        Mean cost C over the grain's section by the chosen plane (the lowest of all
        angles tried).
    spine : (N, 3) float64
        The path the sheet was grown from, grid frame, m.
    """

    origin: np.ndarray
    frame: np.ndarray
    u: np.ndarray
    v: np.ndarray
    height: np.ndarray
    inside: np.ndarray
    angle: float
    mean_cost: float
    spine: np.ndarray

    def local(self, points_grid):
        """(N, 3) grid-frame points → (N, 3) local (u, v, w), m."""
        return (np.asarray(points_grid, dtype=np.float64) - self.origin) @ self.frame

    def height_at(self, u, v):
        """Bilinear h at local (u, v) (arrays of one shape, m); clamped to the grid."""
        hs = self.u[1] - self.u[0] if self.u.size > 1 else 1.0
        nu, nv = self.height.shape
        fu = np.clip((np.asarray(u) - self.u[0]) / hs, 0.0, nu - 1)
        fv = np.clip((np.asarray(v) - self.v[0]) / hs, 0.0, nv - 1)
        iu = np.minimum(fu.astype(np.int64), max(nu - 2, 0))
        iv = np.minimum(fv.astype(np.int64), max(nv - 2, 0))
        tu = fu - iu
        tv = fv - iv
        H = self.height
        iu1 = np.minimum(iu + 1, nu - 1)
        iv1 = np.minimum(iv + 1, nv - 1)
        h0 = H[iu, iv] + tv * (H[iu, iv1] - H[iu, iv])
        h1 = H[iu1, iv] + tv * (H[iu1, iv1] - H[iu1, iv])
        return h0 + tu * (h1 - h0)

    def side(self, points_grid):
        """(N,) bool: True where ``w ≥ h(u, v)`` (the side function of Eq. 15; numba kernel), a point on
        the sheet to rounding (within :data:`~idem_yade.breakage._fracture_kernel.SIDE_TOLERANCE`
        node spacings) on the upper side."""
        pts = np.ascontiguousarray(points_grid, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        hs = self.u[1] - self.u[0] if self.u.size > 1 else 1.0
        out = np.empty(pts.shape[0], dtype=np.bool_)
        _k.side_kernel(pts, self.origin, np.ascontiguousarray(self.frame), self.u[0], self.v[0], hs,
                       np.ascontiguousarray(self.height), out)
        return out

    def side_numpy(self, points_grid):
        """Plain-numpy reference of :meth:`side`."""
        loc = self.local(points_grid)
        hs = self.u[1] - self.u[0] if self.u.size > 1 else 1.0
        return loc[:, 2] >= self.height_at(loc[:, 0], loc[:, 1]) - _k.SIDE_TOLERANCE * hs

    def surface(self):
        """(nu, nv, 3) grid-frame points of the sheet's nodes, m (see :attr:`inside`)."""
        uu, vv = np.meshgrid(self.u, self.v, indexing="ij")
        loc = np.stack([uu, vv, self.height], axis=-1)
        return self.origin + loc @ self.frame.T

    def plane_deviation(self):
        """Rms distance of the sheet's inside nodes from their best-fit plane, m."""
        x = self.surface()[self.inside]
        if x.shape[0] < 3:
            return 0.0
        x = x - x.mean(axis=0)
        normal = np.linalg.svd(x, full_matrices=False)[2][2]
        return float(np.sqrt(np.mean((x @ normal) ** 2)))


# ---------------------------------------------------------------------------------------
# 1. coupling
# ---------------------------------------------------------------------------------------


def couple_contacts(forces, *, fraction=0.5):
    """Pair the strongest contact with every other contact above a fraction of it.

    Parameters
    ----------
    forces : (P, 3) float
        Force on the particle at each contact patch, N.
    fraction : float, keyword-only
        In [0, 1]: a contact joins a couple when ``|f| ≥ fraction · |f_max|`` (and
        ``|f| > 0``).

    Returns
    -------
    tuple of (int, int)
        ``(strongest, other)`` index pairs, by decreasing ``|f_other|`` (ties, to 1e-9 of
        the strongest: lower index first); n usable contacts give up to n − 1 couples,
        each one sheet.
    """
    f = np.asarray(forces, dtype=np.float64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"forces must have shape (P, 3), got {f.shape}")
    fraction = float(fraction)
    if not (0.0 <= fraction <= 1.0):
        raise ValueError(f"coupling fraction must be in [0, 1], got {fraction!r}")
    mag = np.linalg.norm(f, axis=1)
    if f.shape[0] < 2 or not np.any(mag > 0.0):
        return ()
    # forces equal to 1e-9 of the strongest are a tie, whatever the rounding: the lower index first
    level = np.rint(mag / mag.max() * 1e9)
    order = np.lexsort((np.arange(mag.size), -level))
    top = int(order[0])
    limit = fraction * mag[top]
    return tuple((top, int(j)) for j in order[1:] if mag[j] > 0.0 and mag[j] >= limit)


# ---------------------------------------------------------------------------------------
# 3. Boussinesq field (Eq. 13)
# ---------------------------------------------------------------------------------------


def _check_loads(points, load_points, load_forces, radii):
    x = np.ascontiguousarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {x.shape}")
    cp = np.ascontiguousarray(load_points, dtype=np.float64)
    cf = np.ascontiguousarray(load_forces, dtype=np.float64)
    if cp.ndim != 2 or cp.shape[1] != 3 or cf.shape != cp.shape:
        raise ValueError(f"load_points and load_forces must both be (C, 3), got {cp.shape} and {cf.shape}")
    r = np.asarray(radii, dtype=np.float64)
    if r.ndim > 1 or (r.ndim == 1 and r.shape[0] != cp.shape[0]):
        raise ValueError(f"radii must be a length (m) or one per load ({cp.shape[0]}), got shape {r.shape}")
    r = np.ascontiguousarray(np.broadcast_to(r, (cp.shape[0],)))
    if not np.all(np.isfinite(r)) or np.any(r <= 0.0):
        raise ValueError(f"radii must be finite and positive (m), got {np.asarray(radii).tolist()!r}")
    q = np.linalg.norm(cf, axis=1)
    d = cf / np.where(q > 0.0, q, 1.0)[:, None]
    return x, cp, q, np.ascontiguousarray(d), r


def boussinesq_field(points, load_points, load_forces, *, radii):
    """Boussinesq stress of point loads at points inside a grain (Eq. 13; numba kernel).

    ``S(x) = Σ_c 3 Q_c cos θ_c / (2π r_c²)`` with ``Q_c = |f_c|``, ``r_c = |x − x_c|``
    clipped below at the load's patch radius ``a_c``, θ_c the angle between ``x − x_c``
    and the direction ``f_c/|f_c|`` in which the load pushes into the grain, ``cos θ_c``
    clipped at 0 (no stress behind a load); at ``x = x_c`` cos θ = 1. With a physical
    ``a_c``, S at and near a load is the same at any resolution (a one-voxel clip makes
    S_max grow as 1/h²).

    Parameters
    ----------
    points : (N, 3) float
        Where to evaluate, m.
    load_points : (C, 3) float
        Load points, m (same frame).
    load_forces : (C, 3) float
        Force on the grain at each load point, N.
    radii : float or (C,) float, keyword-only
        The loads' patch radii a_c, m (> 0).

    Returns
    -------
    (N,) float64
        S, Pa (≥ 0).
    """
    x, cp, q, d, r = _check_loads(points, load_points, load_forces, radii)
    out = np.empty(x.shape[0])
    _k.boussinesq_kernel(x, cp, q, d, r, out)
    return out


def boussinesq_field_numpy(points, load_points, load_forces, *, radii):
    """Plain-numpy reference of :func:`boussinesq_field` (same arguments and result)."""
    return _k.boussinesq_numpy(*_check_loads(points, load_points, load_forces, radii))


# ---------------------------------------------------------------------------------------
# 4. cost
# ---------------------------------------------------------------------------------------

#: Lowest S_lo relative to S_hi, so that voxels with no stress (behind every load) get a
#: finite logarithm; below it C is 1 + ε.
S_FLOOR = 1e-6


def stress_cost(stress, *, epsilon=1e-3, percentiles=(1.0, 99.0), s_range=None):
    """Inverted stress on a logarithmic scale (DESIGN.md §5).

    ``C = ε + (ln S_hi − ln S′)/(ln S_hi − ln S_lo)`` with ``S′ = clip(S, S_lo, S_hi)``,
    S_lo and S_hi the given percentiles of S over the grain's voxels (S_lo at least
    ``S_FLOOR · S_hi``). C is monotone in S, ε at the most stressed percent of the
    grain, 1 + ε at the least stressed. S falls as 1/r² away from a load, so a linear
    inversion ``(S_max − S)/(S_max − S_min)`` is within a few percent of 1 on all but
    the voxels next to the loads and makes the path a geodesic; on the log scale the
    whole grain has contrast, and percentiles (not the extremes, which depend on the
    clipping and the voxel next to a load) make C the same at any resolution.

    Parameters
    ----------
    stress : (N,) float
        S on the grain's voxels, Pa (≥ 0).
    epsilon : float, keyword-only
        > 0: the cost of the most stressed voxels, so every step costs something.
    percentiles : (float, float), keyword-only
        The percentiles of S (0–100) that map to C = 1 + ε and C = ε.
    s_range : (float, float) or None, keyword-only
        ``(S_lo, S_hi)`` already found by :func:`cost_range` (Pa); None → from
        ``percentiles``.

    Returns
    -------
    (N,) float64
        C in ``[ε, 1 + ε]``; a uniform S gives ``1 + ε`` everywhere.
    """
    s = np.asarray(stress, dtype=np.float64)
    eps = float(epsilon)
    if not math.isfinite(eps) or eps <= 0.0:
        raise ValueError(f"epsilon must be finite and positive, got {epsilon!r}")
    if s.size == 0:
        return s.copy()
    if not np.all(np.isfinite(s)) or np.any(s < 0.0):
        raise ValueError("stress must be finite and >= 0")
    s_lo, s_hi = cost_range(s, percentiles=percentiles) if s_range is None else (float(x) for x in s_range)
    if not s_hi > s_lo:
        return np.full(s.shape, 1.0 + eps)
    ls = np.log(np.clip(s, s_lo, s_hi))
    return eps + (math.log(s_hi) - ls) / (math.log(s_hi) - math.log(s_lo))


def cost_range(stress, *, percentiles=(1.0, 99.0)):
    """``(S_lo, S_hi)`` of :func:`stress_cost`: the percentiles of S, S_lo ≥ ``S_FLOOR · S_hi``, Pa."""
    s = np.asarray(stress, dtype=np.float64)
    lo_p, hi_p = (float(x) for x in percentiles)
    if not (0.0 <= lo_p < hi_p <= 100.0):
        raise ValueError(f"percentiles must satisfy 0 <= lo < hi <= 100, got {percentiles!r}")
    if s.size == 0:
        raise ValueError("stress is empty")
    s_lo, s_hi = np.percentile(s, [lo_p, hi_p])
    return max(float(s_lo), S_FLOOR * float(s_hi)), float(s_hi)


def uniform_cost(n_voxels, *, epsilon=1e-3):
    """The same cost ``1 + ε`` on every voxel: the geodesic reference (no stress)."""
    eps = float(epsilon)
    if not math.isfinite(eps) or eps <= 0.0:
        raise ValueError(f"epsilon must be finite and positive, got {epsilon!r}")
    return np.full(int(n_voxels), 1.0 + eps)


def cost_box(grain, cost):
    """Per-voxel costs ``(n,)`` (order of ``grain.index``) → the box array, inf outside the grain."""
    c = np.asarray(cost, dtype=np.float64)
    if c.shape != (grain.n_voxels,):
        raise ValueError(f"cost must have one value per grain voxel ({grain.n_voxels}), got shape {c.shape}")
    return grain.scatter(c, fill=np.inf)


@dataclass(frozen=True)
class Cost:
    """The cost of a fracture through a grain: on its voxels and anywhere inside it.

    Dijkstra and the plane search use the voxel values; the path's refinement and the
    sheet's recursion sample the cost between voxel centres. Two kinds:

    - ``"stress"`` (:meth:`stress`): the log stress cost of :func:`stress_cost`, and
      between voxels the same formula with S evaluated from the loads themselves
      (Eq. 13 at the point), not interpolated between voxels: the cost is then the same
      function of position at every resolution, and only the grain's outline is
      voxelised. Outside the grain (trilinear mask < ½) it is ``1 + ε``.
    - ``"voxels"`` (:meth:`from_voxels`, :meth:`uniform`): any positive cost given on
      the voxels, trilinear between their centres (a corner outside the grain takes the
      mean of its cell's inside corners; a cell with no inside corner costs the highest
      value).

    Attributes
    ----------
    kind : {"stress", "voxels"}
    voxels : (n,) float64
        C on the grain's voxels (order of ``GrainVoxels.index``).
    box : (bx, by, bz) float64
        The same on the grain's box, inf outside the grain.
    epsilon : float
        Least cost.
    loads : Loads or None
        The loads of a ``"stress"`` cost (grid frame).
    s_range : (float, float)
        ``(S_lo, S_hi)`` of a ``"stress"`` cost, Pa; NaN otherwise.
    """

    kind: str
    voxels: np.ndarray
    box: np.ndarray
    epsilon: float
    loads: Loads | None
    s_range: tuple
    _model: tuple

    @classmethod
    def stress(cls, grain, loads, *, epsilon=1e-3, percentiles=(1.0, 99.0)):
        """The log stress cost of the Boussinesq field of ``loads`` (a :class:`Loads`) in ``grain``."""
        s = boussinesq_field(grain.points, loads.points, loads.forces, radii=loads.radii)
        s_lo, s_hi = cost_range(s, percentiles=percentiles)
        c = stress_cost(s, epsilon=epsilon, s_range=(s_lo, s_hi))
        h = grain.voxel_size
        q = np.linalg.norm(loads.forces, axis=1)
        d = loads.forces / np.where(q > 0.0, q, 1.0)[:, None]
        eps = float(epsilon)
        # S with r in voxels is S in Pa times h²
        if s_hi > s_lo:
            lhi, llo = math.log(s_hi * h * h), math.log(s_lo * h * h)
        else:  # a uniform field: every point costs 1 + ε
            lhi, llo = math.inf, math.inf
        par = np.array([1.0 + eps, eps, lhi, llo])
        box = cost_box(grain, c)
        model = (
            _k.KIND_STRESS,
            box,
            grain.mask_f,
            np.ascontiguousarray(grain.to_index(loads.points)),
            np.ascontiguousarray(d),
            np.ascontiguousarray(q),
            np.ascontiguousarray(loads.radii / h),
            par,
        )
        return cls(kind="stress", voxels=c, box=box, epsilon=eps, loads=loads, s_range=(s_lo, s_hi), _model=model)

    @classmethod
    def from_voxels(cls, grain, values):
        """A cost given on the grain's voxels ``(n,)``, > 0, trilinear between them."""
        c = np.asarray(values, dtype=np.float64)
        if c.shape != (grain.n_voxels,):
            raise ValueError(f"cost must have one value per grain voxel ({grain.n_voxels}), got shape {c.shape}")
        if not (np.all(np.isfinite(c)) and np.all(c > 0.0)):
            raise ValueError("voxel costs must be finite and > 0")
        box = cost_box(grain, c)
        cmax = float(c.max())
        model = (
            _k.KIND_VOXELS,
            box,
            grain.mask_f,
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros(0),
            np.zeros(0),
            np.array([cmax, float(c.min()), 0.0, 0.0]),
        )
        return cls(kind="voxels", voxels=c, box=box, epsilon=float(c.min()), loads=None,
                   s_range=(math.nan, math.nan), _model=model)

    @classmethod
    def uniform(cls, grain, *, epsilon=1e-3):
        """``1 + ε`` everywhere: the shortest path and the flattest sheet (the geodesic reference)."""
        return cls.from_voxels(grain, uniform_cost(grain.n_voxels, epsilon=epsilon))

    def at(self, grain, points_grid, *, gradient=False, _reference=False):
        """C at grid-frame points (m) of ``grain``, as the path and the sheet sample it.

        Returns (N,) C, and with ``gradient`` also (N, 3) dC/dx per voxel (box axes).
        """
        pts = np.ascontiguousarray(grain.to_index(np.asarray(points_grid, dtype=np.float64).reshape(-1, 3)))
        if _reference:
            c, g = _k.cost_grad_numpy(self._model, pts)
        else:
            c = np.empty(pts.shape[0])
            g = np.empty((pts.shape[0], 3))
            _k.cost_points_kernel(self._model, pts, c, g)
        return (c, g) if gradient else c


# ---------------------------------------------------------------------------------------
# 5. path: Dijkstra, then the continuous curve
# ---------------------------------------------------------------------------------------


def snap_to_grain(grain, points_grid):
    """Box index of the grain voxel nearest to each point (ties within 1e-9 voxel²: lowest C-order index).

    Parameters
    ----------
    grain : GrainVoxels
    points_grid : (P, 3) float
        Grid-frame points, m (on or near the grain).

    Returns
    -------
    (P, 3) int64
        Indices into ``grain.mask``.
    """
    pts = np.atleast_2d(np.asarray(points_grid, dtype=np.float64))
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise ValueError(f"points must be finite with shape (P, 3), got shape {pts.shape}")
    f = grain.to_index(pts)
    out = np.empty((pts.shape[0], 3), dtype=np.int64)
    shape = np.array(grain.mask.shape)
    for n, x in enumerate(f):
        # Strategy: look in a growing window around the point before scanning every voxel.
        radius = 2
        while True:
            lo = np.clip(np.floor(x).astype(np.int64) - radius, 0, shape)
            hi = np.clip(np.floor(x).astype(np.int64) + radius + 2, 0, shape)
            sub = grain.mask[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
            if sub.any():
                cand = np.argwhere(sub) + lo
                # rounding makes ties (a point midway between voxels) exact, so they go
                # to the lowest index whatever the last bits of the point are
                d2 = np.round(np.sum((cand - x) ** 2, axis=1), 9)
                best = int(np.argmin(d2))
                # the window holds every voxel within `radius` of x, so a hit nearer
                # than that is the global nearest
                if d2[best] <= radius * radius or np.all(lo == 0) and np.all(hi == shape):
                    out[n] = cand[best]
                    break
            if np.all(lo == 0) and np.all(hi == shape):
                raise ValueError("the grain has no voxel")  # unreachable for a GrainVoxels
            radius *= 2
    return out


def shortest_path(cost, start, end):
    """Least-cost path on the 26-connected voxel graph (Dijkstra; numba kernel).

    The edge weight from voxel a to a neighbour b is ``½ (C_a + C_b) |b − a|`` with
    ``|b − a| ∈ {1, √2, √3}`` voxels — the rule of ``skimage.graph.MCP_Geometric``
    (``fully_connected=True``), the reference the tests compare it with. Cells with
    ``C = inf`` (outside the grain) are never entered. The search stops when ``end`` is
    reached.

    Parameters
    ----------
    cost : (nx, ny, nz) float
        Cost per cell, > 0 or inf.
    start, end : (3,) int
        Cell indices, both with finite cost.

    Returns
    -------
    path : (N, 3) int64
        Cells from ``start`` to ``end`` inclusive; empty when ``end`` is unreachable.
    total : float
        The path's cost (inf when unreachable).
    """
    c = np.asarray(cost, dtype=np.float64)
    if c.ndim != 3:
        raise ValueError(f"cost must be a 3-D array, got shape {c.shape}")
    if np.any(np.isnan(c)) or np.any(c <= 0.0):
        raise ValueError("cost must be > 0 (or inf where not traversable); it has NaN or values <= 0")
    ends = []
    for name, p in (("start", start), ("end", end)):
        p = np.asarray(p).reshape(-1)
        if p.size != 3 or not np.issubdtype(p.dtype, np.integer):
            raise ValueError(f"{name} must be 3 integer indices, got {p!r}")
        if np.any(p < 0) or np.any(p >= c.shape):
            raise ValueError(f"{name} {p.tolist()} is outside the cost array of shape {c.shape}")
        if not np.isfinite(c[tuple(p)]):
            raise ValueError(f"{name} {p.tolist()} is a non-traversable cell (cost inf)")
        ends.append(p.astype(np.int64) + 1)
    # Strategy: an inf border makes every neighbour of a traversable cell a valid flat index.
    padded = np.pad(c, 1, constant_values=np.inf)
    shape = np.array(padded.shape)
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    offsets = _k.OFFSETS @ strides
    lengths = np.sqrt(np.sum(_k.OFFSETS**2, axis=1).astype(np.float64))
    if padded.size >= 2**31 - 1:
        raise ValueError(f"cost array of {padded.size} cells is too large for the int32 kernel")
    s = int(ends[0] @ strides)
    g = int(ends[1] @ strides)
    flat, total = _k.dijkstra_kernel(padded.ravel(), s, g, offsets, lengths)
    path = np.stack(np.unravel_index(flat, padded.shape), axis=1) - 1
    return path.astype(np.int64), float(total)


def refine_path(grain, cost, path_index, *, ends=None, tolerance=1e-3, max_steps=2000, _reference=False):
    """Relax a voxel path into the continuous curve of least ``∫ C ds`` (numba kernel).

    A Dijkstra path on the voxel graph is a geodesic of the graph, not of the grain: its
    steps are the 26 lattice directions (lengths off by up to 8 % with direction), and
    on a flat cost many paths tie, so the one found zigzags by several voxels. Here the
    path is a polyline in box indices whose energy ``Σ ½ (C_i + C_{i+1}) |x_{i+1} − x_i|``
    (C sampled by :meth:`Cost.at`) is lowered by gradient descent, coarse to fine: 2, 4,
    8, … segments, each level started from the one before, up to segments of about a
    voxel. Should the result cost more than the voxel path itself (the coarse levels
    found another valley), the descent is run from the voxel path too and the curve of
    lower energy is kept. Points never leave the grain. On a uniform cost the result is the
    straight chord where the grain lets it be; on a stress cost it follows the stress,
    the same curve at any resolution.

    Parameters
    ----------
    grain : GrainVoxels
    cost : Cost
    path_index : (N, 3) int
        The Dijkstra path in box indices of ``grain.mask``.
    ends : (2, 3) float or None, keyword-only
        The two load points, grid frame, m (inside the grain); None → the path's end voxels.
    tolerance : float, keyword-only
        A level stops when a step moves no point by more than this, voxels.
    max_steps : int, keyword-only
        Most descent steps per level.
    _reference : bool
        Use the plain-numpy reference of the kernels (for the tests).

    Returns
    -------
    points : (M, 3) float64
        The curve in the grid frame, m, from the first end to the second.
    energy : float
        Its ``∫ C ds`` (ds in voxels).
    """
    path = np.asarray(path_index, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3 or path.shape[0] < 1:
        raise ValueError(f"path must be (N >= 1, 3) voxel indices, got shape {path.shape}")
    if not isinstance(cost, Cost):
        raise TypeError(f"cost must be a fracture.Cost, got {type(cost).__name__}")
    if ends is not None:
        e = grain.to_index(np.asarray(ends, dtype=np.float64).reshape(2, 3))
        path = np.concatenate([e[:1], path, e[1:]])
    path = path[np.r_[True, np.any(np.diff(path, axis=0) != 0.0, axis=1)]]  # no zero-length steps
    if path.shape[0] < 2:
        return grain.to_grid(np.repeat(path, 2, axis=0)), 0.0
    cm = cost._model
    maskf = cm[2]
    if _reference:
        refine, resample, energy = _k.refine_numpy, _k.resample_numpy, _k.polyline_energy_numpy
    else:
        refine, resample, energy = _k.refine_kernel, _k.resample_kernel, _k.polyline_energy
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    n_final = max(2, int(math.ceil(arc[-1])))

    def start_from(curve, n):
        """n + 1 points at equal arc length along ``curve``; any that falls outside the
        grain (a resampled chord can cut a corner) goes back to the voxel path."""
        x = resample(np.ascontiguousarray(curve), n + 1)
        bad = _k.mask_value_numpy(maskf, x) < 0.5
        bad[[0, -1]] = False
        if bad.any():
            k = np.searchsorted(arc, np.linspace(0.0, arc[-1], n + 1)[bad]).clip(0, path.shape[0] - 1)
            x[bad] = path[k]
        return np.ascontiguousarray(x)

    curve = path
    n = 2
    while True:
        n = min(n, n_final)
        curve = refine(cm, start_from(curve, n), int(max_steps), float(tolerance))[0]
        if n == n_final:
            break
        n *= 2
    e_c2f = energy(cm, curve)
    lattice = start_from(path, n_final)
    if e_c2f <= energy(cm, lattice):
        return grain.to_grid(curve), float(e_c2f)
    # the coarse levels found a worse valley than Dijkstra's: descend from its path instead
    direct = refine(cm, lattice, int(max_steps), float(tolerance))[0]
    e_direct = energy(cm, direct)
    best, e_best = (curve, e_c2f) if e_c2f <= e_direct else (direct, e_direct)
    return grain.to_grid(best), float(e_best)


def fracture_path(grain, cost, ends, *, refine=True, **refine_kw):
    """The fracture path between two load points: Dijkstra on the voxels, then :func:`refine_path`.

    Parameters
    ----------
    grain : GrainVoxels
    cost : Cost
    ends : (2, 3) float
        The two load points, grid frame, m (inside the grain: :class:`Loads`).
    refine : bool, keyword-only
        False: the spine is the voxel path itself, its ends moved to the load points.
    **refine_kw
        Passed to :func:`refine_path`.

    Returns
    -------
    Path or None
        None when the second point cannot be reached from the first.
    """
    ends = np.asarray(ends, dtype=np.float64).reshape(2, 3)
    a, b = snap_to_grain(grain, ends)
    vox, total = shortest_path(cost.box, a, b)
    if vox.shape[0] == 0:
        return None
    if refine:
        points, energy = refine_path(grain, cost, vox, ends=ends, **refine_kw)
    else:
        points = np.concatenate([ends[:1], grain.to_grid(vox[1:-1]), ends[1:]])
        energy = total
    return Path(voxels=vox + grain.lo, points=points, cost=float(total), energy=float(energy))


# ---------------------------------------------------------------------------------------
# 6. fracture sheet (Eq. 14)
# ---------------------------------------------------------------------------------------


def _perpendicular_basis(e1):
    """Two unit vectors completing e1 to a right-handed frame, chosen deterministically."""
    ref = np.eye(3)[int(np.argmin(np.abs(e1)))]
    p = ref - (ref @ e1) * e1
    p /= np.linalg.norm(p)
    q = np.cross(e1, p)
    return p, q


def _inside_nodes(mask, points_index):
    idx = np.rint(points_index).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.array(mask.shape)), axis=-1)
    out = np.zeros(idx.shape[:-1], dtype=bool)
    sel = idx[ok]
    out[ok] = mask[sel[:, 0], sel[:, 1], sel[:, 2]]
    return out


def plane_costs(grain, cost, origin, e1, n_angles, *, _reference=False):
    """Mean cost over the grain's section by each plane through ``origin`` containing ``e1``.

    The planes have normals ``cos φ p + sin φ q`` (p, q: :func:`_perpendicular_basis` of
    e1) at ``φ_k = (k + ½) π / n_angles``. A section weighs each grain voxel by the tent
    ``max(0, 1 − d)`` of its distance d to the plane in voxels, so the weights sum to
    the section's area (voxels²) and the mean varies smoothly with the angle.

    Parameters
    ----------
    grain : GrainVoxels
    cost : Cost
    origin : (3,) float
        A point of every plane, box indices.
    e1 : (3,) float
        Unit vector in every plane.
    n_angles : int

    Returns
    -------
    angles : (n_angles,) float64
        φ_k, rad.
    mean : (n_angles,) float64
        Mean C over each section (inf for an empty one).
    area : (n_angles,) float64
        Each section's area, voxels².
    """
    c = np.ascontiguousarray(cost.voxels)
    p, q = _perpendicular_basis(np.asarray(e1, dtype=np.float64))
    # Strategy: half-step offset, so no candidate plane is a lattice plane (whose voxel
    # centres would all lie exactly on it and go to one side) when e1 is a lattice axis.
    angles = np.pi * (np.arange(n_angles) + 0.5) / n_angles
    rel = np.ascontiguousarray(grain.index - np.asarray(origin, dtype=np.float64))
    fn = _k.plane_sums_numpy if _reference else _k.plane_sums_kernel
    total, area = fn(rel, c, p, q, np.cos(angles), np.sin(angles), 1.0)
    mean = np.where(area > 0, total / np.where(area > 0, area, 1.0), np.inf)
    return angles, mean, area


def best_angle(angles, mean, area):
    """The angle of lowest mean cost, refined between the sampled angles.

    The sampled minimum is picked first (ties within 1e-9 relative: the smaller
    section, within 1e-9 relative too, then the lower angle); then the vertex of the parabola through it and its
    two neighbours (the angles are periodic in π) moves it by at most half a step, so
    the orientation varies continuously with the stress instead of jumping between
    sampled angles as the resolution changes. A tie with a neighbour (a grain and loads
    symmetric about the plane midway, whose voxel centres the plane would pass through)
    keeps the sampled angle, which is never a lattice plane.

    Returns
    -------
    angle : float
        rad.
    index : int
        The sampled angle it was refined from.
    """
    best = mean.min()
    tied = np.flatnonzero(mean <= best + 1e-9 * abs(best))
    small = area[tied].min()
    pick = int(tied[area[tied] <= small + 1e-9 * abs(small)][0])
    n = angles.size
    if n < 3:
        return float(angles[pick]), pick
    m0, mm, mp = mean[pick], mean[(pick - 1) % n], mean[(pick + 1) % n]
    curv = mm - 2.0 * m0 + mp
    tol = 1e-9 * abs(m0)
    if not (np.isfinite(curv) and mm > m0 + tol and mp > m0 + tol):
        return float(angles[pick]), pick
    step = math.pi / n
    shift = float(np.clip(0.5 * step * (mm - mp) / curv, -0.5 * step, 0.5 * step))
    return float(angles[pick] + shift), pick


def fracture_sheet(
    grain,
    spine,
    cost,
    *,
    n_angles=24,
    penalty=2e-3,
    coupling=None,
    smoothing=0.0,
    _reference=False,
):
    """Extend a path into a sheet that separates the grain (Eq. 14, "3D minimum error cut").

    Construction (DESIGN.md §5):

    - Frame: e1 along the spine's first → last point; e3 ⟂ e1 is the normal, among
      ``n_angles`` angles ``(k + ½) π / n_angles`` about e1, of the plane through the
      spine's ends with the **lowest mean cost** over the grain's section
      (:func:`plane_costs`): on the log cost this weighs the stress over the whole
      section, not only next to the loads. Ties within 1e-9 relative go to the smaller
      section (less new surface), then the lower angle; e2 = e3 × e1.
    - Cost on a (u, v, w) grid of one-voxel spacing, sampled by :meth:`Cost.at`
      (outside the grain: the highest cost, flat, so outside never pulls the sheet).
    - Height field ``w = h(u, v)``: in each layer u it is pinned at the spine (the
      spine's mean v, w in that layer; beyond the spine's ends, those of its nearest
      end) and grown outward in +v and −v by the cumulative-minimum recursion
      ``E(v, w) = C(u, v, w) + min_{dw ∈ {−1, 0, 1}} (E(v ∓ 1, w + dw) + penalty |dw|)``,
      then backtracked from the cheapest end (ties: the flattest). Layers are done from
      the middle of the spine outward, each coupled to its finished neighbour by
      ``coupling · |w − h_neighbour(v)|``. Costs and penalties are both summed per
      voxel, so their ratio — and the sheet — does not change with the resolution.
    - Last, h is smoothed by a Gaussian of ``smoothing`` (m) weighted by whether the
      sheet is inside the grain (a normalised convolution), so only the part inside
      shapes it.

    Parameters
    ----------
    grain : GrainVoxels
    spine : (N, 3) float
        The path, grid frame, m (:attr:`Path.points`), first → last load point.
    cost : Cost
        The cost the path was found on.
    n_angles : int, keyword-only
        Orientations of the plane tried, ≥ 1.
    penalty : float, keyword-only
        Cost per voxel of change of w between neighbouring columns (cost scale 1):
        a slope of 1 costs ``penalty`` per unit length as a cost of 1 does.
    coupling : float or None, keyword-only
        Cost per voxel of distance from the neighbouring layer's sheet; None → penalty.
    smoothing : float, keyword-only
        Gaussian sigma of the final smoothing of h, m (0: none).
    _reference : bool
        Use the plain-numpy reference of the recursion kernel (for the tests).

    Returns
    -------
    Sheet
    """
    spine = np.asarray(spine, dtype=np.float64)
    if spine.ndim != 2 or spine.shape[1] != 3 or spine.shape[0] < 2:
        raise ValueError(f"spine must be (N >= 2, 3) grid-frame points, got shape {spine.shape}")
    n_angles = int(n_angles)
    if n_angles < 1:
        raise ValueError(f"n_angles must be >= 1, got {n_angles}")
    for name, val in (("penalty", penalty), ("smoothing", smoothing)):
        if not (math.isfinite(float(val)) and float(val) >= 0.0):
            raise ValueError(f"{name} must be finite and >= 0, got {val!r}")
    coupling = float(penalty if coupling is None else coupling)
    if not isinstance(cost, Cost):
        raise TypeError(f"cost must be a fracture.Cost, got {type(cost).__name__}")

    spine = grain.to_index(spine)
    a = spine[0]
    b = spine[-1]
    if np.linalg.norm(b - a) < 1e-9:
        raise ValueError("the spine starts and ends at the same point; no sheet direction")
    e1 = (b - a) / np.linalg.norm(b - a)
    p, q = _perpendicular_basis(e1)
    angles, mean, area = plane_costs(grain, cost, a, e1, n_angles)
    phi, pick = best_angle(angles, mean, area)
    e3 = math.cos(phi) * p + math.sin(phi) * q
    e2 = np.cross(e3, e1)
    frame = np.stack([e1, e2, e3], axis=1)

    rel = grain.index - a
    loc = rel @ frame
    lo = np.floor(loc.min(axis=0)) - 1.0
    hi = np.ceil(loc.max(axis=0)) + 1.0
    u0, v0 = lo[0], lo[1]
    nu = int(hi[0] - lo[0]) + 1
    nv = int(hi[1] - lo[1]) + 1

    # spine: the path's mean (v, w) per layer u; layers without path points interpolated
    sp = (spine - a) @ frame
    layer = np.clip(np.rint(sp[:, 0] - u0).astype(np.int64), 0, nu - 1)
    cnt = np.bincount(layer, minlength=nu)
    have = np.flatnonzero(cnt)
    sv = np.bincount(layer, weights=sp[:, 1], minlength=nu)[have] / cnt[have]
    sw = np.bincount(layer, weights=sp[:, 2], minlength=nu)[have] / cnt[have]
    all_layers = np.arange(nu)
    spine_v = np.interp(all_layers, have, sv)
    spine_w = np.interp(all_layers, have, sw)

    mid = int(round(0.5 * (have[0] + have[-1])))
    order = np.r_[np.arange(mid, nu), np.arange(mid - 1, -1, -1)].astype(np.int64)
    parent = np.r_[-1, np.arange(mid, nu - 1), np.arange(mid, 0, -1)].astype(np.int64)
    kernel = _k.sheet_kernel_numpy if _reference else _k.sheet_kernel
    height = kernel(
        cost._model, a, e1, e2, e3, u0, v0, nv, lo[2], hi[2], spine_v, spine_w, order, parent, float(penalty), coupling
    )

    uu, vv = np.meshgrid(u0 + np.arange(nu), v0 + np.arange(nv), indexing="ij")

    def inside_of(hgt):
        pts = a + np.stack([uu, vv, hgt], axis=-1) @ frame.T
        return _inside_nodes(grain.mask, pts)

    sigma = float(smoothing) / grain.voxel_size
    if sigma > 0.0:
        wt = inside_of(height).astype(np.float64)
        num = ndimage.gaussian_filter(height * wt, sigma, mode="nearest")
        den = ndimage.gaussian_filter(wt, sigma, mode="nearest")
        plain = ndimage.gaussian_filter(height, sigma, mode="nearest")
        height = np.where(den > 1e-6, num / np.maximum(den, 1e-300), plain)
    inside = inside_of(height)

    hvox = grain.voxel_size
    return Sheet(
        origin=grain.to_grid(a),
        frame=frame,
        u=hvox * (u0 + np.arange(nu)),
        v=hvox * (v0 + np.arange(nv)),
        height=hvox * height,
        inside=inside,
        angle=phi,
        mean_cost=float(mean[pick]),
        spine=grain.to_grid(spine),
    )
