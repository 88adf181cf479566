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

Steps 1–4 (the grain's voxels and loads, coupling, field, cost) are in the private
``_fracture_field`` module, re-exported here. The kernels (numba) and their plain-numpy
references are in the private ``_fracture_kernel`` module. A picture of the steps on a grain: ``idem-yade demo
out.png`` or ``python3 -m idem_yade.results.fracture_demo --demo out.png``
(:mod:`idem_yade.results.fracture_demo`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from . import _fracture_kernel as _k
from ._fracture_field import (Cost, GrainVoxels, Loads, boussinesq_field, boussinesq_field_numpy, cost_box, cost_range,
                              couple_contacts, snap_to_grain, stress_cost, uniform_cost)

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
# the path and the sheet
# ---------------------------------------------------------------------------------------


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
# 5. path: Dijkstra, then the continuous curve
# ---------------------------------------------------------------------------------------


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
