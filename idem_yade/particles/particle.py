"""Image-based particles: a voxel grain's smoothed signed distance field, mass properties and surface nodes (paper §2.1.1).

Contract: an :class:`ImageParticle` is pure data and geometry, in SI units. It never
leaks voxel indices: what it returns is in metres, either in its **grid frame** (the
frame of the mask it was built from: input index ``(i, j, k)`` sits at
``origin + voxel_size * (i, j, k)``) or in its **body frame** (origin at the centroid,
axes along the principal axes of inertia), and each method says which.

``grid = centroid + axes @ body``  and  ``body = axes.T @ (grid - centroid)``.

World placement (position, orientation) belongs to the scene, not to the particle:
``world = pos + R @ body`` with ``R`` the body → world rotation.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage import measure

from . import field as _field

__all__ = ["ImageParticle", "as_binary_mask", "voxels_across", "MIN_VOXELS_ACROSS"]

log = logging.getLogger(__name__)

_STRUCT26 = np.ones((3, 3, 3), dtype=bool)


def as_binary_mask(mask, *, largest_component=False, name="mask"):
    """Check a grain image and return it as a 3-D bool array.

    Raises ``ValueError`` (naming what is wrong) for a non-3-D, empty or non-binary
    image, and for one with more than one 26-connected solid unless
    ``largest_component=True``, in which case the largest one is kept.
    """
    m = np.asarray(mask)
    if m.ndim != 3:
        raise ValueError(f"{name} must be a 3-D voxel image, got shape {m.shape}")
    if m.dtype != bool:
        if not (np.issubdtype(m.dtype, np.number)):
            raise ValueError(f"{name} must be binary (bool or 0/1), got dtype {m.dtype}")
        values = np.unique(m)
        if not np.all(np.isin(values, (0, 1))):
            shown = ", ".join(str(v) for v in values[:6]) + (", ..." if values.size > 6 else "")
            raise ValueError(
                f"{name} must be binary (0/1 or bool); it has {values.size} distinct values ({shown}). "
                "Threshold it first, e.g. grains.load_mask(path, threshold=...)"
            )
        m = m.astype(bool)
    if not m.any():
        raise ValueError(f"{name} of shape {m.shape} is empty: no voxel is inside the grain")
    labels, n = ndimage.label(m, structure=_STRUCT26)
    if n > 1:
        if not largest_component:
            sizes = np.bincount(labels.ravel())[1:]
            raise ValueError(
                f"{name} has {n} separate 26-connected solids (sizes {sorted(sizes.tolist(), reverse=True)[:5]} voxels); "
                "pass largest_component=True to keep the largest"
            )
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        m = labels == int(np.argmax(sizes))
    return m


#: Fewest voxels across its thinnest direction (:func:`voxels_across`) an imaged grain may
#: have. Below it the signed-distance field has no inside deeper than a voxel (the
#: smoothing of one voxel then erases it) and the surface holds a handful of nodes: a
#: 1-voxel grain is one node. The generated grains keep their short axis at 3 voxels or
#: more (:func:`idem_yade.particles.grains.angular_grain`), the same floor.
MIN_VOXELS_ACROSS = 3


def voxels_across(mask):
    """Voxels across a grain in its thinnest direction: the extent of its voxel centres, plus one.

    The extent is the smallest along the grain's principal axes and the grid's axes.

    ``mask`` is a 3-D bool array. A single voxel is 1 across, a 20 × 20 × 3 plate 3, a
    ball of diameter d voxels about d (whatever its orientation in the grid).
    """
    idx = np.argwhere(np.asarray(mask, dtype=bool)).astype(np.float64)
    if idx.shape[0] < 2:
        return float(idx.shape[0])
    r = idx - idx.mean(axis=0)
    _, vecs = np.linalg.eigh(r.T @ r)
    # the grid's axes too: a cube's principal axes are any three (its inertia is isotropic)
    return float(min(np.ptp(r @ vecs, axis=0).min(), np.ptp(r, axis=0).min())) + 1.0


def _positive(name, value, *, allow_none=False):
    if value is None and allow_none:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be finite and positive, got {value!r}")
    return v


def _principal_frame(tensor):
    """Eigen-decomposition with a deterministic, right-handed choice of axes."""
    moments, axes = np.linalg.eigh(tensor)
    for a in range(2):
        col = axes[:, a]
        if col[np.argmax(np.abs(col))] < 0.0:
            axes[:, a] = -col
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])
    return moments, axes


def _thin(points, spacing):
    """Keep one point per cubic cell of edge ``spacing``: the one nearest its cell's mean.

    Strategy: sort points by a cell key, then a segmented argmin over the sorted keys;
    deterministic and O(N log N).
    """
    cells = np.floor(points / spacing).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    order = np.argsort(key, kind="stable")
    key_sorted = key[order]
    starts = np.flatnonzero(np.r_[True, key_sorted[1:] != key_sorted[:-1]])
    counts = np.diff(np.r_[starts, key_sorted.size])
    mean = np.add.reduceat(points[order], starts, axis=0) / counts[:, None]
    d2 = np.sum((points[order] - np.repeat(mean, counts, axis=0)) ** 2, axis=1)
    group = np.repeat(np.arange(starts.size), counts)
    # lexsort: by group, then distance; the first of each group is its nearest point
    pick = np.lexsort((d2, group))
    first = np.flatnonzero(np.r_[True, group[pick][1:] != group[pick][:-1]])
    return np.sort(order[pick[first]])


class ImageParticle:
    """A rigid grain defined by a voxel image (docs/design.md §3).

    Build one with :meth:`from_mask`. Attributes (read-only numpy arrays, SI units):

    ========================  ===================================================
    ``voxel_size``            voxel edge h, m
    ``density``               kg/m³
    ``volume``, ``mass``      m³ (voxel count × h³), kg
    ``centroid``              (3,) grid frame, m
    ``inertia``               (3,) principal moments about the centroid, ascending, kg·m²
    ``axes``                  (3, 3) body → grid rotation; column a is principal axis a
    ``nodes``                 (N, 3) surface nodes, body frame, m (on D = 0)
    ``normals``               (N, 3) outward unit normals at the nodes, body frame
    ``bounding_radius``       max distance of the surface from the centroid, m
    ``equivalent_diameter``   (6 V / π)^(1/3), m
    ``mask``                  (nx, ny, nz) bool, padded grid of the field
    ``field``                 (nx, ny, nz) smoothed signed distance, m, > 0 inside
    ``field_origin``          (3,) grid-frame position of field index (0, 0, 0), m
    ``origin``                (3,) grid-frame position of the input mask's index (0, 0, 0)
    ``n_voxels``              number of voxels of the grain
    ``bounded``               True for a fragment: ``field`` is bounded by its parent's
                              (it does not rebuild from ``mask`` alone)
    ========================  ===================================================
    """

    __slots__ = (
        "voxel_size",
        "density",
        "smoothing",
        "curvature_correction",
        "normal_smoothing",
        "node_spacing",
        "volume",
        "mass",
        "n_voxels",
        "centroid",
        "inertia",
        "axes",
        "nodes",
        "normals",
        "bounding_radius",
        "equivalent_diameter",
        "mask",
        "field",
        "field_origin",
        "origin",
        "pad",
        "bounded",
    )

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_mask(
        cls,
        mask,
        voxel_size,
        *,
        density,
        smoothing=1.0,
        curvature_correction=False,
        normal_smoothing=2.0,
        node_spacing=None,
        largest_component=False,
        origin=(0.0, 0.0, 0.0),
        parent=None,
        min_voxels_across=None,
    ):
        """Build a particle from a binary voxel image.

        Parameters
        ----------
        mask : (nx, ny, nz) array of bool or 0/1
            The grain, True inside; one 26-connected solid. It may touch the border
            (it is padded). A grain (not a fragment) of fewer than
            :data:`MIN_VOXELS_ACROSS` voxels across its thinnest direction
            (:func:`voxels_across`) is refused (ValueError with its size).
        voxel_size : float
            Voxel edge, m.
        density : float, keyword-only
            kg/m³.
        smoothing : float
            Gaussian sigma of the field smoothing, in voxels (docs/design.md §3 step 3). A grain
            too thin for it (a small fragment) is smoothed less: ``smoothing`` on the
            particle is the sigma used.
        curvature_correction : bool
            Remove the shrinkage that smoothing causes on curved surfaces
            (:func:`idem_yade.particles.field.smooth`). Off by default: the correction sharpens
            edges again and can push the edge of one fragment into its sibling where a
            fracture surface meets the grain's surface, while plain smoothing only ever
            rounds edges inwards (a sphere of R voxels shrinks by sigma²/R voxels).
        normal_smoothing : float
            Gaussian sigma (voxels) of the field whose gradient gives the nodes' stored
            outward normals; the contact law itself uses the gradient of ``field``.
        node_spacing : float or None
            Target distance between surface nodes, m; None → 2 voxels. Must be at
            least a tenth of a voxel.
        largest_component : bool
            Keep only the largest 26-connected solid instead of refusing the image.
        origin : (3,) float
            Grid-frame position of the mask's index (0, 0, 0), m; fragments pass the
            position of their crop inside the parent's grid so they share its frame.
        parent : ImageParticle or None
            The grain this one is a fragment of, sharing its grid frame. Its field is
            bounded by the parent's (``min(D, D_parent)``: a fragment never reaches beyond
            its parent's surface, though it may be smoothed less). The parent's
            surface nodes that lie on this grain's surface (within 0.05 voxel of D = 0)
            are kept as they are; new nodes are added only on the fracture faces
            (inside the parent) and where the kept nodes leave a hole (none within two
            spacings, as at the rim of a fracture face). A fragment then touches its
            neighbours with the nodes its parent did, so breaking a loaded grain puts
            no new springs, and no energy, into its contacts.
        min_voxels_across : float or None
            Refuse a grain of fewer voxels across (:func:`voxels_across`); None:
            :data:`MIN_VOXELS_ACROSS` for a grain, no floor for a fragment (``parent``
            given: its size is the breakage's minimum fragment).
        """
        h = _positive("voxel_size", voxel_size)
        rho = _positive("density", density)
        sigma = float(smoothing)
        if not math.isfinite(sigma) or sigma < 0.0:
            raise ValueError(f"smoothing must be finite and >= 0 voxels, got {smoothing!r}")
        spacing = 2.0 * h if node_spacing is None else _positive("node_spacing", node_spacing)
        if spacing < 0.1 * h:
            raise ValueError(
                f"node_spacing {spacing:.3g} m is smaller than a tenth of the voxel size {h:.3g} m"
            )
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(origin)):
            raise ValueError(f"origin must be finite, got {origin.tolist()}")
        m = as_binary_mask(mask, largest_component=largest_component)

        # crop to the grain's bounding box: the field then costs what the grain needs
        nz = np.nonzero(m)
        lo = np.array([a.min() for a in nz])
        hi = np.array([a.max() for a in nz]) + 1
        m = m[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        floor = (MIN_VOXELS_ACROSS if parent is None else 0) if min_voxels_across is None else float(min_voxels_across)
        if floor > 0:
            across = voxels_across(m)
            if across < floor:
                raise ValueError(
                    f"grain too small to resolve: {across:.3g} voxels across its thinnest direction "
                    f"({int(m.sum())} voxels, {across * h:.3g} m at a voxel of {h:.3g} m); a grain needs at least "
                    f"{floor:g} voxels across for a surface of nodes and a field with an inside: "
                    "image it finer, or leave it out (particles_from_labels' min_voxels)")
        pad = max(3, int(math.ceil(3.0 * sigma)) + 2)

        self = object.__new__(cls)
        self.voxel_size = h
        self.density = rho
        self.curvature_correction = bool(curvature_correction)
        self.normal_smoothing = float(normal_smoothing)
        self.node_spacing = spacing
        self.origin = origin
        self.pad = pad
        self.field_origin = origin + h * (lo - pad)
        self.mask = np.pad(m, pad, constant_values=False)
        raw = _field.signed_distance(m, h, pad=pad)
        # A grain thinner than the smoothing would vanish from the smoothed field (small
        # fragments do): the sigma used is capped by the grain's half-thickness.
        depth = float(raw.max()) / h
        sigma_used = min(sigma, depth / 1.5)
        while True:
            self.field = _field.smooth(raw, sigma_used, curvature_correction=curvature_correction, voxel_size=h)
            if self.field.max() > 0.25 * raw.max() or sigma_used == 0.0:
                break
            sigma_used = sigma_used / 2.0 if sigma_used > 0.1 else 0.0
        if sigma_used < sigma:
            log.debug("smoothing reduced from %.3g to %.3g voxels for a grain %.2f voxels deep", sigma, sigma_used, depth)
        self.smoothing = sigma_used
        self.bounded = parent is not None
        if self.bounded:
            self.field = self._within(parent)

        # mass properties from the voxels (docs/design.md §3 step 4)
        idx = np.argwhere(self.mask).astype(np.float64)
        pts = self.field_origin + h * idx
        n = idx.shape[0]
        self.n_voxels = n
        self.volume = n * h**3
        self.mass = rho * self.volume
        c = pts.mean(axis=0)
        r = pts - c
        mv = rho * h**3
        tensor = mv * (np.sum(r * r) * np.eye(3) - r.T @ r) + n * mv * h * h / 6.0 * np.eye(3)
        self.centroid = c
        self.inertia, self.axes = _principal_frame(tensor)
        self.equivalent_diameter = (6.0 * self.volume / math.pi) ** (1.0 / 3.0)

        # surface nodes on D = 0 (docs/design.md §3 step 5)
        verts = self._surface_vertices()
        self.bounding_radius = float(np.sqrt(np.max(np.sum((verts - c) ** 2, axis=1))))
        nodes_grid = verts[_thin(verts, spacing)]
        if parent is not None:
            if not isinstance(parent, ImageParticle) or parent.voxel_size != h:
                raise ValueError("parent must be an ImageParticle with the same voxel size")
            nodes_grid = self._with_inherited(nodes_grid, parent, spacing)
        normals_grid = self._normals_grid(raw, nodes_grid)
        self.nodes = (nodes_grid - c) @ self.axes
        self.normals = normals_grid @ self.axes
        for name in ("mask", "field", "field_origin", "origin", "centroid", "inertia", "axes", "nodes", "normals"):
            getattr(self, name).flags.writeable = False
        log.debug(
            "ImageParticle: %d voxels, %d nodes, d_eq = %.4g m", n, self.nodes.shape[0], self.equivalent_diameter
        )
        return self

    def _surface_vertices(self):
        h = self.voxel_size
        verts, _, _, _ = measure.marching_cubes(self.field, level=0.0, spacing=(h, h, h))
        return verts + self.field_origin

    def _within(self, parent):
        """This fragment's field bounded by its parent's: ``min(D, D_parent)`` on the common grid.

        A small fragment is smoothed less than its parent (its smoothing is capped by its
        thickness), so its own zero level bulges up to a fraction of a voxel beyond the
        parent's surface. Bounded by the parent's field, a fragment never reaches where
        its parent did not: breaking a grain puts no node into, and no node of, a
        neighbour the parent was not touching, so it adds no energy to the contacts.
        """
        if not isinstance(parent, ImageParticle) or parent.voxel_size != self.voxel_size:
            raise ValueError("parent must be an ImageParticle with the same voxel size")
        h = self.voxel_size
        idx = np.indices(self.field.shape).reshape(3, -1).T
        dp, _ = _field.trilinear(parent.field, parent.field_origin, h, self.field_origin + h * idx)
        dp = dp.reshape(self.field.shape)
        return np.where(dp == _field.OUTSIDE, self.field, np.minimum(self.field, dp))

    def _with_inherited(self, new_nodes, parent, spacing):
        """The parent's nodes on this surface, plus new nodes on the fracture faces (grid frame)."""
        h = self.voxel_size
        q = parent.body_to_grid(parent.nodes)
        d, _ = _field.trilinear(self.field, self.field_origin, h, q)
        kept = q[np.abs(d) < 0.05 * h]
        if kept.shape[0] == 0:
            return new_nodes
        inside_parent, _ = _field.trilinear(parent.field, parent.field_origin, h, new_nodes)
        dist, _ = cKDTree(kept).query(new_nodes)
        add = ((inside_parent > 0.05 * h) & (dist > 0.75 * spacing)) | (dist > 2.0 * spacing)
        return np.vstack([kept, new_nodes[add]])

    def _normals_grid(self, raw, points_grid):
        """Outward unit normals: central-difference gradient of the raw field smoothed by
        ``normal_smoothing`` (capped like ``smoothing`` for thin grains), trilinearly
        interpolated at the points."""
        sigma = min(self.normal_smoothing, max(self.smoothing, float(raw.max()) / self.voxel_size / 1.5))
        smoothed = _field.smooth(raw, sigma)
        g = np.empty((points_grid.shape[0], 3))
        for a, comp in enumerate(np.gradient(smoothed, self.voxel_size)):
            g[:, a], _ = _field.trilinear(comp, self.field_origin, self.voxel_size, points_grid)
        norm = np.linalg.norm(g, axis=1, keepdims=True)
        return -g / np.where(norm > 0.0, norm, 1.0)

    # ------------------------------------------------------------------ frames
    def grid_to_body(self, points_grid):
        """(N, 3) grid-frame points (m) → body frame (m)."""
        return (np.asarray(points_grid, dtype=np.float64) - self.centroid) @ self.axes

    def body_to_grid(self, points_body):
        """(N, 3) body-frame points (m) → grid frame (m)."""
        return np.asarray(points_body, dtype=np.float64) @ self.axes.T + self.centroid

    # ------------------------------------------------------------------ geometry
    def distance(self, points_body):
        """Signed distance (m, > 0 inside) and its gradient at body-frame points.

        Returns
        -------
        D : (N,) float64
            Trilinear value of the smoothed field; ``field.OUTSIDE`` outside the grid.
        grad : (N, 3) float64
            Gradient of the trilinear interpolant, in the body frame (dimensionless).
        """
        pts = np.atleast_2d(np.asarray(points_body, dtype=np.float64))
        d, g = _field.trilinear(self.field, self.field_origin, self.voxel_size, self.body_to_grid(pts))
        return d, g @ self.axes

    def voxel_centres(self, frame="body"):
        """(n_voxels, 3) centres of the grain's voxels, in ``"body"`` or ``"grid"`` frame, m."""
        pts = self.field_origin + self.voxel_size * np.argwhere(self.mask)
        if frame == "grid":
            return pts
        if frame == "body":
            return self.grid_to_body(pts)
        raise ValueError(f"frame must be 'body' or 'grid', got {frame!r}")

    def surface_mesh(self, frame="body"):
        """Triangle surface on D = 0 at full voxel resolution: ``(vertices (V, 3) m, faces (F, 3) int)``."""
        h = self.voxel_size
        verts, faces, _, _ = measure.marching_cubes(self.field, level=0.0, spacing=(h, h, h))
        verts = verts + self.field_origin
        if frame == "body":
            verts = self.grid_to_body(verts)
        elif frame != "grid":
            raise ValueError(f"frame must be 'body' or 'grid', got {frame!r}")
        return verts, faces

    @property
    def n_nodes(self):
        return self.nodes.shape[0]

    def __repr__(self):
        return (
            f"ImageParticle(d_eq={self.equivalent_diameter:.4g} m, voxels={self.n_voxels}, "
            f"nodes={self.n_nodes}, mass={self.mass:.4g} kg)"
        )
