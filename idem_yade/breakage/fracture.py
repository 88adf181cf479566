"""Fracture surfaces of a loaded grain: contact coupling, Boussinesq field, inverted cost, Dijkstra path and fracture sheet (paper §2.2.1–2.2.2, Eqs. 13–14).

Contract: the functions here work on one particle's voxels in the particle's **grid
frame**, in metres (a :class:`GrainVoxels` holds the grain's voxels in the bounding box
of its mask). Voxel indices appear only where the algorithm is a voxel-graph one
(:func:`shortest_path`, :attr:`Path.voxels`) and say which grid they index. Nothing here
changes a particle. DESIGN.md §5 fixes how each step of the method is read:

1. :func:`couple_contacts` — the strongest contact paired with every other one whose
   force is at least a fraction of it.
2. :func:`boussinesq_field` — ``S(x) = Σ_c 3 Q_c cos θ_c / (2π r_c²)`` (Eq. 13) on the
   grain's voxels.
3. :func:`stress_cost` — ``C = ε + (S_max − S)/(S_max − S_min)`` inside, not traversable
   outside.
4. :func:`shortest_path` — Dijkstra on the 26-connected voxel graph (numba kernel; the
   edge weight from voxel a to its neighbour b is ``½ (C_a + C_b) |b − a|``, the rule of
   ``skimage.graph.MCP_Geometric``, which the tests compare it with).
5. :func:`fracture_sheet` — the path as the spine of a height field ``w = h(u, v)``
   grown outward by the cumulative-minimum recursion (Eq. 14) and smoothed; it separates
   the grain into the sides ``w ≥ h`` and ``w < h``.

A picture of the steps on a grain: ``idem-yade demo out.png`` or ``python3 -m idem_yade.breakage --demo out.png``
(:mod:`idem_yade.results.fracture_demo`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

__all__ = [
    "GrainVoxels",
    "Path",
    "Sheet",
    "couple_contacts",
    "boussinesq_field",
    "boussinesq_field_numpy",
    "stress_cost",
    "snap_to_grain",
    "shortest_path",
    "fracture_sheet",
]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------
# the grain's voxels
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

    def scatter(self, values, fill=0.0):
        """Per-voxel values (n,) → box-shaped array with ``fill`` outside the grain."""
        out = np.full(self.mask.shape, fill, dtype=np.float64)
        out[self.mask] = values
        return out


@dataclass(frozen=True)
class Path:
    """A Dijkstra path between two contacts.

    Attributes
    ----------
    voxels : (N, 3) int64
        Indices into the particle's ``mask`` grid, from the first contact to the second.
    points : (N, 3) float64
        Their centres in the particle's grid frame, m.
    cost : float
        Sum of edge weights ``½ (C_a + C_b) |b − a|`` (``|b − a|`` in voxels).
    """

    voxels: np.ndarray
    points: np.ndarray
    cost: float


@dataclass(frozen=True)
class Sheet:
    """A fracture sheet: the height field ``w = h(u, v)`` over a plane (grid frame, m).

    A point x has local coordinates ``(u, v, w) = frame.T @ (x − origin)``; it lies on
    the ``+`` side when ``w ≥ h(u, v)`` (bilinear in u and v; clamped at the edges of
    the grid, which covers the whole grain).

    Attributes
    ----------
    origin : (3,) float64
        Grid-frame point with (u, v, w) = 0 (the first contact's voxel), m.
    frame : (3, 3) float64
        Columns e1 (first contact → second), e2, e3 (normal of the plane), right-handed.
    u, v : (nu,), (nv,) float64
        Coordinates of the height field's nodes, m (spacing one voxel).
    height : (nu, nv) float64
        h at the nodes, m.
    inside : (nu, nv) bool
        Whether the sheet's node lies inside the grain (the part that matters).
    angle : float
        The chosen orientation of e3 about e1, rad (among ``n_angles`` in [0, π)).
    mean_stress : float
        Mean Boussinesq stress over the grain's section by the chosen plane, Pa.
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
    mean_stress: float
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
        """(N,) bool: True where ``w ≥ h(u, v)`` (the side function of Eq. 15; numba kernel)."""
        pts = np.ascontiguousarray(points_grid, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        hs = self.u[1] - self.u[0] if self.u.size > 1 else 1.0
        out = np.empty(pts.shape[0], dtype=np.bool_)
        _side_kernel(pts, self.origin, np.ascontiguousarray(self.frame), self.u[0], self.v[0], hs,
                     np.ascontiguousarray(self.height), out)
        return out

    def side_numpy(self, points_grid):
        """Plain-numpy reference of :meth:`side`."""
        loc = self.local(points_grid)
        return loc[:, 2] >= self.height_at(loc[:, 0], loc[:, 1])

    def surface(self):
        """(nu, nv, 3) grid-frame points of the sheet's nodes, m (see :attr:`inside`)."""
        uu, vv = np.meshgrid(self.u, self.v, indexing="ij")
        loc = np.stack([uu, vv, self.height], axis=-1)
        return self.origin + loc @ self.frame.T


@numba.njit(cache=True)
def _side_kernel(pts, origin, frame, u0, v0, hs, height, out):
    nu, nv = height.shape
    for n in range(pts.shape[0]):
        dx = pts[n, 0] - origin[0]
        dy = pts[n, 1] - origin[1]
        dz = pts[n, 2] - origin[2]
        u = dx * frame[0, 0] + dy * frame[1, 0] + dz * frame[2, 0]
        v = dx * frame[0, 1] + dy * frame[1, 1] + dz * frame[2, 1]
        w = dx * frame[0, 2] + dy * frame[1, 2] + dz * frame[2, 2]
        fu = min(max((u - u0) / hs, 0.0), nu - 1.0)
        fv = min(max((v - v0) / hs, 0.0), nv - 1.0)
        iu = min(int(fu), max(nu - 2, 0))
        iv = min(int(fv), max(nv - 2, 0))
        tu = fu - iu
        tv = fv - iv
        iu1 = min(iu + 1, nu - 1)
        iv1 = min(iv + 1, nv - 1)
        h0 = height[iu, iv] + tv * (height[iu, iv1] - height[iu, iv])
        h1 = height[iu1, iv] + tv * (height[iu1, iv1] - height[iu1, iv])
        out[n] = w >= h0 + tu * (h1 - h0)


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
        ``(strongest, other)`` index pairs, by decreasing ``|f_other|`` (ties: lower
        index first); n usable contacts give up to n − 1 couples, each one sheet.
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
    order = np.lexsort((np.arange(mag.size), -mag))
    top = int(order[0])
    limit = fraction * mag[top]
    return tuple((top, int(j)) for j in order[1:] if mag[j] > 0.0 and mag[j] >= limit)


# ---------------------------------------------------------------------------------------
# 2. Boussinesq field (Eq. 13)
# ---------------------------------------------------------------------------------------


def _check_loads(points, contact_points, contact_forces, min_distance):
    x = np.ascontiguousarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {x.shape}")
    cp = np.ascontiguousarray(contact_points, dtype=np.float64)
    cf = np.ascontiguousarray(contact_forces, dtype=np.float64)
    if cp.ndim != 2 or cp.shape[1] != 3 or cf.shape != cp.shape:
        raise ValueError(f"contact_points and contact_forces must both be (C, 3), got {cp.shape} and {cf.shape}")
    rmin = float(min_distance)
    if not math.isfinite(rmin) or rmin <= 0.0:
        raise ValueError(f"min_distance must be finite and positive (m), got {min_distance!r}")
    q = np.linalg.norm(cf, axis=1)
    d = cf / np.where(q > 0.0, q, 1.0)[:, None]
    return x, cp, q, np.ascontiguousarray(d), rmin


@numba.njit(cache=True)
def _boussinesq_kernel(x, cp, q, d, rmin, out):
    inv2pi = 1.0 / (2.0 * math.pi)
    for n in range(x.shape[0]):
        s = 0.0
        for c in range(cp.shape[0]):
            dx = x[n, 0] - cp[c, 0]
            dy = x[n, 1] - cp[c, 1]
            dz = x[n, 2] - cp[c, 2]
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            if r > 0.0:
                cos = (dx * d[c, 0] + dy * d[c, 1] + dz * d[c, 2]) / r
            else:
                cos = 1.0
            if cos > 0.0:
                rr = max(r, rmin)
                s += 3.0 * q[c] * cos * inv2pi / (rr * rr)
        out[n] = s


def boussinesq_field(points, contact_points, contact_forces, *, min_distance):
    """Boussinesq stress of point loads at points inside a grain (Eq. 13; numba kernel).

    ``S(x) = Σ_c 3 Q_c cos θ_c / (2π r_c²)`` with ``Q_c = |f_c|``, ``r_c = |x − x_c|``
    clipped below at ``min_distance``, θ_c the angle between ``x − x_c`` and the
    direction ``f_c/|f_c|`` in which the load pushes into the grain, ``cos θ_c`` clipped
    at 0 (no stress behind a load); at ``x = x_c`` cos θ = 1.

    Parameters
    ----------
    points : (N, 3) float
        Where to evaluate, m.
    contact_points : (C, 3) float
        Load points, m (same frame).
    contact_forces : (C, 3) float
        Force on the grain at each load point, N.
    min_distance : float, keyword-only
        Lower clip of r, m (one voxel).

    Returns
    -------
    (N,) float64
        S, Pa (≥ 0).
    """
    x, cp, q, d, rmin = _check_loads(points, contact_points, contact_forces, min_distance)
    out = np.empty(x.shape[0])
    _boussinesq_kernel(x, cp, q, d, rmin, out)
    return out


def boussinesq_field_numpy(points, contact_points, contact_forces, *, min_distance):
    """Plain-numpy reference of :func:`boussinesq_field` (same arguments and result)."""
    x, cp, q, d, rmin = _check_loads(points, contact_points, contact_forces, min_distance)
    out = np.zeros(x.shape[0])
    for c in range(cp.shape[0]):
        dx = x - cp[c]
        r = np.linalg.norm(dx, axis=1)
        cos = np.where(r > 0.0, dx @ d[c] / np.where(r > 0.0, r, 1.0), 1.0)
        rr = np.maximum(r, rmin)
        out += np.where(cos > 0.0, 3.0 * q[c] * cos / (2.0 * math.pi * rr * rr), 0.0)
    return out


# ---------------------------------------------------------------------------------------
# 3. cost
# ---------------------------------------------------------------------------------------


def stress_cost(stress, *, epsilon=1e-3):
    """Inverted, normalised stress: ``C = ε + (S_max − S)/(S_max − S_min)`` (DESIGN.md §5).

    Parameters
    ----------
    stress : (N,) float
        S on the grain's voxels, Pa.
    epsilon : float, keyword-only
        > 0: the cost of the most stressed voxel, so every step costs something.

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
    smax = float(s.max())
    smin = float(s.min())
    if not smax > smin:
        return np.full(s.shape, 1.0 + eps)
    return eps + (smax - s) / (smax - smin)


# ---------------------------------------------------------------------------------------
# 4. Dijkstra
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


_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)])


@numba.njit(cache=True)
def _dijkstra_kernel(cost, start, goal, offsets, lengths):
    """Bidirectional Dijkstra on a flat cost array whose border cells are all inf.

    Strategy: two searches (from start and from goal; the graph is undirected with
    symmetric weights) on indexed binary heaps with decrease-key, so each node is in a
    heap at most once; the side with the smaller top key advances; the search stops
    when the two top keys add up to at least the best start–goal connection seen, which
    is then the least cost (exact). Per-node state of both sides is interleaved
    (index 2·node + side), so one cache line serves both.
    """
    n = cost.size
    dist = np.full(2 * n, np.inf)
    prev = np.full(2 * n, -1, dtype=np.int32)
    where = np.full(2 * n, -1, dtype=np.int32)  # -1 never seen, -2 settled, else heap slot
    keys = np.empty((2, n))
    nodes = np.empty((2, n), dtype=np.int32)
    size = np.zeros(2, dtype=np.int64)
    if start == goal:
        out = np.empty(1, dtype=np.int64)
        out[0] = start
        return out, 0.0
    dist[2 * start] = 0.0
    dist[2 * goal + 1] = 0.0
    keys[0, 0] = 0.0
    nodes[0, 0] = start
    keys[1, 0] = 0.0
    nodes[1, 0] = goal
    size[0] = 1
    size[1] = 1
    where[2 * start] = 0
    where[2 * goal + 1] = 0
    best = np.inf
    meet = -1
    while size[0] > 0 and size[1] > 0:
        if keys[0, 0] + keys[1, 0] >= best:
            break
        side = 0 if keys[0, 0] <= keys[1, 0] else 1
        other = 1 - side
        d = keys[side, 0]
        u = nodes[side, 0]
        where[2 * u + side] = -2
        # pop: sift the last element down from the root
        sz = size[side] - 1
        if sz > 0:
            key = keys[side, sz]
            node = nodes[side, sz]
            i = 0
            while True:
                left = 2 * i + 1
                if left >= sz:
                    break
                small = left
                if left + 1 < sz and keys[side, left + 1] < keys[side, left]:
                    small = left + 1
                if key <= keys[side, small]:
                    break
                keys[side, i] = keys[side, small]
                nodes[side, i] = nodes[side, small]
                where[2 * nodes[side, i] + side] = i
                i = small
            keys[side, i] = key
            nodes[side, i] = node
            where[2 * node + side] = i
        size[side] = sz
        cu = cost[u]
        for k in range(offsets.size):
            w = u + offsets[k]
            cw = cost[w]
            if not (cw < np.inf):
                continue
            ws = 2 * w + side
            slot = where[ws]
            if slot == -2:
                continue
            nd = d + 0.5 * (cu + cw) * lengths[k]
            if nd < dist[ws]:
                dist[ws] = nd
                prev[ws] = u
                if slot < 0:
                    slot = size[side]
                    size[side] = slot + 1
                # decrease-key: sift up from the slot
                i = slot
                while i > 0:
                    parent = (i - 1) >> 1
                    if keys[side, parent] <= nd:
                        break
                    keys[side, i] = keys[side, parent]
                    nodes[side, i] = nodes[side, parent]
                    where[2 * nodes[side, i] + side] = i
                    i = parent
                keys[side, i] = nd
                nodes[side, i] = w
                where[ws] = i
            dother = dist[2 * w + other]
            if dother < np.inf:
                total = dist[ws] + dother
                if total < best:
                    best = total
                    meet = w
    if meet < 0:
        return np.empty(0, dtype=np.int64), np.inf
    # the forward chain start .. meet, then the backward chain meet .. goal
    nf = 1
    v = meet
    while v != start:
        v = prev[2 * v]
        nf += 1
    nb = 0
    v = meet
    while v != goal:
        v = prev[2 * v + 1]
        nb += 1
    path = np.empty(nf + nb, dtype=np.int64)
    v = meet
    for j in range(nf - 1, -1, -1):
        path[j] = v
        v = prev[2 * v]
    v = meet
    for j in range(nf, nf + nb):
        v = prev[2 * v + 1]
        path[j] = v
    return path, dist[2 * meet] + dist[2 * meet + 1]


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
    offsets = _OFFSETS @ strides
    lengths = np.sqrt(np.sum(_OFFSETS**2, axis=1).astype(np.float64))
    if padded.size >= 2**31 - 1:
        raise ValueError(f"cost array of {padded.size} cells is too large for the int32 kernel")
    s = int(ends[0] @ strides)
    g = int(ends[1] @ strides)
    flat, total = _dijkstra_kernel(padded.ravel(), s, g, offsets, lengths)
    path = np.stack(np.unravel_index(flat, padded.shape), axis=1) - 1
    return path.astype(np.int64), float(total)


# ---------------------------------------------------------------------------------------
# 5. fracture sheet (Eq. 14)
# ---------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _plane_scores(rel, stress, p, q, cos_a, sin_a, half):
    n_ang = cos_a.size
    total = np.zeros(n_ang)
    count = np.zeros(n_ang, dtype=np.int64)
    for n in range(rel.shape[0]):
        a = rel[n, 0] * p[0] + rel[n, 1] * p[1] + rel[n, 2] * p[2]
        b = rel[n, 0] * q[0] + rel[n, 1] * q[1] + rel[n, 2] * q[2]
        for k in range(n_ang):
            if abs(cos_a[k] * a + sin_a[k] * b) <= half:
                total[k] += stress[n]
                count[k] += 1
    return total, count


@numba.njit(cache=True, inline="always")
def _sample(cost, cout, x, y, z):
    """Trilinear cost at a box-index point; outside corners take the mean of the cell's
    inside corners (so the grain's surface is sampled at inside values, and outside
    never pulls the sheet), and a cell with no inside corner costs ``cout``."""
    nx, ny, nz = cost.shape
    if not (x >= 0.0 and y >= 0.0 and z >= 0.0 and x <= nx - 1 and y <= ny - 1 and z <= nz - 1):
        return cout
    i = min(int(x), nx - 2)
    j = min(int(y), ny - 2)
    k = min(int(z), nz - 2)
    tx = x - i
    ty = y - j
    tz = z - k
    acc = 0.0
    w_in = 0.0
    s_in = 0.0
    n_in = 0
    for a in range(2):
        wa = tx if a else 1.0 - tx
        for b in range(2):
            wb = ty if b else 1.0 - ty
            for c in range(2):
                wc = tz if c else 1.0 - tz
                v = cost[i + a, j + b, k + c]
                if v < np.inf:
                    acc += wa * wb * wc * v
                    w_in += wa * wb * wc
                    s_in += v
                    n_in += 1
    if n_in == 0:
        return cout
    return acc + (1.0 - w_in) * (s_in / n_in)


@numba.njit(cache=True)
def _sheet_kernel(cost, cout, o, e1, e2, e3, u0, v0, nv, wlo, whi, spine_v, spine_w, order, parent, penalty, coupling):
    nu = spine_v.size
    height = np.zeros((nu, nv))
    for t in range(nu):
        iu = order[t]
        ip = parent[t]
        ws = spine_w[iu]
        kmin = int(math.floor(wlo - ws))
        kmax = int(math.ceil(whi - ws))
        nk = kmax - kmin + 1
        ks = -kmin
        js = int(round(spine_v[iu] - v0))
        js = min(max(js, 0), nv - 1)
        u = u0 + iu
        table = np.empty((nv, nk))
        for j in range(nv):
            v = v0 + j
            for kk in range(nk):
                w = ws + kmin + kk
                x = o[0] + u * e1[0] + v * e2[0] + w * e3[0]
                y = o[1] + u * e1[1] + v * e2[1] + w * e3[1]
                z = o[2] + u * e1[2] + v * e2[2] + w * e3[2]
                c = _sample(cost, cout, x, y, z)
                if ip >= 0:
                    c += coupling * abs(w - height[ip, j])
                table[j, kk] = c
        height[iu, js] = ws
        back = np.zeros((nv, nk), dtype=np.int8)
        for direction in (1, -1):
            energy = np.full(nk, np.inf)
            energy[ks] = 0.0
            j = js
            while 0 <= j + direction < nv:
                jn = j + direction
                nxt = np.empty(nk)
                for kk in range(nk):
                    best = energy[kk]
                    step = 0
                    if kk > 0 and energy[kk - 1] + penalty < best:
                        best = energy[kk - 1] + penalty
                        step = -1
                    if kk < nk - 1 and energy[kk + 1] + penalty < best:
                        best = energy[kk + 1] + penalty
                        step = 1
                    nxt[kk] = best + table[jn, kk]
                    back[jn, kk] = step
                energy = nxt
                j = jn
            if j == js:
                continue
            # the end with the least cumulative cost; ties go to the flattest (nearest ks)
            kbest = -1
            for kk in range(nk):
                if kbest < 0 or energy[kk] < energy[kbest] or (
                    energy[kk] == energy[kbest] and abs(kk - ks) < abs(kbest - ks)
                ):
                    kbest = kk
            kk = kbest
            while j != js:
                height[iu, j] = ws + kmin + kk
                kk += back[j, kk]
                j -= direction
    return height


def _sample_numpy(cost, cout, pts):
    """Plain-numpy reference of :func:`_sample` at (N, 3) box-index points."""
    shape = np.array(cost.shape)
    ok = np.all((pts >= 0.0) & (pts <= shape - 1), axis=1)
    f = np.where(ok[:, None], pts, 0.0)
    i0 = np.minimum(f.astype(np.int64), shape - 2)
    t = f - i0
    acc = np.zeros(len(pts))
    w_in = np.zeros(len(pts))
    s_in = np.zeros(len(pts))
    n_in = np.zeros(len(pts))
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                v = cost[i0[:, 0] + a, i0[:, 1] + b, i0[:, 2] + c]
                w = (t[:, 0] if a else 1 - t[:, 0]) * (t[:, 1] if b else 1 - t[:, 1]) * (t[:, 2] if c else 1 - t[:, 2])
                fin = np.isfinite(v)
                acc += np.where(fin, w * np.where(fin, v, 0.0), 0.0)
                w_in += np.where(fin, w, 0.0)
                s_in += np.where(fin, v, 0.0)
                n_in += fin
    out = acc + (1.0 - w_in) * s_in / np.maximum(n_in, 1)
    return np.where(ok & (n_in > 0), out, cout)


def _sheet_kernel_numpy(cost, cout, o, e1, e2, e3, u0, v0, nv, wlo, whi, spine_v, spine_w, order, parent, penalty,
                        coupling):
    """Plain-numpy reference of :func:`_sheet_kernel` (same arguments, same heights)."""
    nu = spine_v.size
    height = np.zeros((nu, nv))
    for iu, ip in zip(order, parent):
        ws = spine_w[iu]
        kmin = int(math.floor(wlo - ws))
        kmax = int(math.ceil(whi - ws))
        nk = kmax - kmin + 1
        ks = -kmin
        js = min(max(int(round(spine_v[iu] - v0)), 0), nv - 1)
        vv, kk = np.meshgrid(v0 + np.arange(nv), ws + kmin + np.arange(nk), indexing="ij")
        pts = o + (u0 + iu) * e1 + vv[..., None] * e2 + kk[..., None] * e3
        table = _sample_numpy(cost, cout, pts.reshape(-1, 3)).reshape(nv, nk)
        if ip >= 0:
            table = table + coupling * np.abs(kk - height[ip][:, None])
        height[iu, js] = ws
        for direction in (1, -1):
            energy = np.full(nk, np.inf)
            energy[ks] = 0.0
            back = np.zeros((nv, nk), dtype=np.int64)
            j = js
            while 0 <= j + direction < nv:
                j += direction
                stay = energy
                down = np.r_[np.inf, energy[:-1]] + penalty  # from kk - 1
                up = np.r_[energy[1:], np.inf] + penalty  # from kk + 1
                step = np.where(down < stay, -1, 0)
                best = np.minimum(stay, down)
                step = np.where(up < best, 1, step)
                best = np.minimum(best, up)
                back[j] = step
                energy = best + table[j]
            if j == js:
                continue
            order_k = np.lexsort((np.abs(np.arange(nk) - ks), energy))
            k = int(order_k[0])
            while j != js:
                height[iu, j] = ws + kmin + k
                k += back[j, k]
                j -= direction
    return height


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


def fracture_sheet(
    grain,
    path_index,
    stress,
    cost,
    *,
    ends=None,
    n_angles=24,
    penalty=2e-3,
    coupling=None,
    smoothing=1.0,
    _reference=False,
):
    """Extend a path into a sheet that separates the grain (Eq. 14, "3D minimum error cut").

    Construction (DESIGN.md §5):

    - Spine: the path, moved by less than a voxel so that it ends at the contact points
      themselves (``ends``; the shift blends linearly along the path from the first
      end's to the second's, each clipped to one voxel), so the sheet does not inherit
      the half-voxel offsets of snapping.
    - Frame: e1 along the spine's first → last point; e3 ⟂ e1 is the normal, among
      ``n_angles`` angles ``(k + ½) π / n_angles`` about e1, of the plane through the
      spine's ends with the highest mean ``stress`` over the grain's section (voxels
      within half a voxel of the plane); ties within 1e-9 relative go to the smaller
      section, then the lower angle; e2 = e3 × e1.
    - Cost on a (u, v, w) grid of one-voxel spacing, trilinear; a corner outside the
      grain takes the mean of its cell's inside corners and a cell wholly outside costs
      the highest inside cost, so outside never pulls the sheet.
    - Height field ``w = h(u, v)``: in each layer u it is pinned at the spine (the
      spine's mean v, w in that layer; beyond the spine's ends, those of its nearest
      end) and grown outward in +v and −v by the cumulative-minimum recursion
      ``E(v, w) = C(u, v, w) + min_{dw ∈ {−1, 0, 1}} (E(v ∓ 1, w + dw) + penalty |dw|)``,
      then backtracked from the cheapest end (ties: the flattest). Layers are done from
      the middle of the spine outward, each coupled to its finished neighbour by
      ``coupling · |w − h_neighbour(v)|``.
    - Last, h is smoothed by a Gaussian weighted by whether the sheet is inside the
      grain (a normalised convolution), so only the part inside shapes it.

    Parameters
    ----------
    grain : GrainVoxels
    path_index : (N, 3) int
        The spine: a path in box indices of ``grain.mask`` (first → last contact).
    ends : (2, 3) float or None, keyword-only
        The two contact points, grid frame, m; None → the path's end voxels.
    stress : (n,) float
        S on the grain's voxels (order of ``grain.index``), Pa.
    cost : (bx, by, bz) float
        The box cost array the path was found on (inf outside the grain).
    n_angles : int, keyword-only
        Orientations of the plane tried, ≥ 1.
    penalty : float
        Cost per voxel of change of w between neighbouring columns (cost scale 1).
    coupling : float or None
        Cost per voxel of distance from the neighbouring layer's sheet; None → penalty.
    smoothing : float
        Gaussian sigma of the final smoothing of h, voxels (0: none).
    _reference : bool
        Use the plain-numpy reference of the recursion kernel (for the tests).

    Returns
    -------
    Sheet
    """
    path = np.asarray(path_index)
    if path.ndim != 2 or path.shape[1] != 3 or path.shape[0] < 2:
        raise ValueError(f"path must be (N >= 2, 3) voxel indices, got shape {path.shape}")
    n_angles = int(n_angles)
    if n_angles < 1:
        raise ValueError(f"n_angles must be >= 1, got {n_angles}")
    for name, val in (("penalty", penalty), ("smoothing", smoothing)):
        if not (math.isfinite(float(val)) and float(val) >= 0.0):
            raise ValueError(f"{name} must be finite and >= 0, got {val!r}")
    coupling = float(penalty if coupling is None else coupling)
    stress = np.asarray(stress, dtype=np.float64)
    if stress.shape != (grain.n_voxels,):
        raise ValueError(f"stress must have one value per grain voxel ({grain.n_voxels}), got {stress.shape}")
    cost = np.ascontiguousarray(cost, dtype=np.float64)
    if cost.shape != grain.mask.shape:
        raise ValueError(f"cost must have the box shape {grain.mask.shape}, got {cost.shape}")

    spine = path.astype(np.float64)
    if ends is not None:
        ends = grain.to_index(np.asarray(ends, dtype=np.float64).reshape(2, 3))
        shift = ends - spine[[0, -1]]
        shift /= np.maximum(np.linalg.norm(shift, axis=1, keepdims=True), 1.0)
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(spine, axis=0), axis=1))]
        t = (arc / arc[-1])[:, None] if arc[-1] > 0 else np.zeros((spine.shape[0], 1))
        spine = spine + (1.0 - t) * shift[0] + t * shift[1]
    a = spine[0]
    b = spine[-1]
    if np.linalg.norm(b - a) < 1e-9:
        raise ValueError("the spine starts and ends at the same point; no sheet direction")
    e1 = (b - a) / np.linalg.norm(b - a)
    p, q = _perpendicular_basis(e1)
    # Strategy: half-step offset, so no candidate plane is a lattice plane (whose voxel
    # centres would all lie exactly on it and go to one side) when e1 is a lattice axis.
    angles = np.pi * (np.arange(n_angles) + 0.5) / n_angles
    rel = grain.index - a
    total, count = _plane_scores(rel, stress, p, q, np.cos(angles), np.sin(angles), 0.5)
    mean = np.where(count > 0, total / np.maximum(count, 1), -np.inf)
    best = mean.max()
    tied = np.flatnonzero(mean >= best - 1e-9 * abs(best))
    pick = int(tied[np.lexsort((tied, count[tied]))[0]])
    phi = float(angles[pick])
    e3 = math.cos(phi) * p + math.sin(phi) * q
    e2 = np.cross(e3, e1)
    frame = np.stack([e1, e2, e3], axis=1)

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
    cout = float(np.max(cost[np.isfinite(cost)]))

    kernel = _sheet_kernel_numpy if _reference else _sheet_kernel
    height = kernel(
        cost, cout, a, e1, e2, e3, u0, v0, nv, lo[2], hi[2], spine_v, spine_w, order, parent, float(penalty), coupling
    )

    uu, vv = np.meshgrid(u0 + np.arange(nu), v0 + np.arange(nv), indexing="ij")

    def inside_of(hgt):
        pts = a + np.stack([uu, vv, hgt], axis=-1) @ frame.T
        return _inside_nodes(grain.mask, pts)

    if smoothing > 0.0:
        wt = inside_of(height).astype(np.float64)
        num = ndimage.gaussian_filter(height * wt, smoothing, mode="nearest")
        den = ndimage.gaussian_filter(wt, smoothing, mode="nearest")
        plain = ndimage.gaussian_filter(height, smoothing, mode="nearest")
        height = np.where(den > 1e-6, num / np.maximum(den, 1e-300), plain)
    inside = inside_of(height)

    hvox = grain.voxel_size
    origin = grain.to_grid(a)
    return Sheet(
        origin=origin,
        frame=frame,
        u=hvox * (u0 + np.arange(nu)),
        v=hvox * (v0 + np.arange(nv)),
        height=hvox * height,
        inside=inside,
        angle=phi,
        mean_stress=float(mean[pick]),
        spine=grain.to_grid(spine),
    )
