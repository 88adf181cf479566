"""Steps 1–4 of the fracture method: the grain's voxels and its loads, coupling, Boussinesq field (Eq. 13), cost.

Contract: private to :mod:`idem_yade.breakage.fracture`, which re-exports the public
names (import them from there) and whose docstring numbers the steps of the method.
Everything works in the particle's grid frame, in metres.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from . import _fracture_kernel as _k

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
# the grain voxel nearest to a point (used by the loads and the path)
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
