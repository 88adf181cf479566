"""The contact law's parameters and what it returns: :class:`ContactParams`, :class:`ContactResult` and its views, the critical step.

Contract: the public names here are those of :mod:`idem_yade.mechanics.contact`, which
re-exports them (import them from there); the law itself is described in that module's
docstring and computed by :mod:`idem_yade.mechanics._contact_kernel`. Units are SI;
everything is in the world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


# =======================================================================================
# public data
# =======================================================================================


#: Area per surface node at the reference sampling, m²: the mean share of the surface
#: of a node of a 48-voxel sphere of 0.75 mm (the paper's grain) at the default 2-voxel
#: node spacing (measured: 1.7614e-6 m² of surface over 2,327 nodes; a test recomputes
#: it). With ``stiffness="per_area"`` a node of this area has Table 1's stiffness.
REFERENCE_NODE_AREA = 7.569e-10

#: The node stiffness laws of :class:`ContactParams`.
STIFFNESS_LAWS = ("per_area", "per_node")


@dataclass(frozen=True)
class ContactParams:
    """Parameters of the contact law (paper Table 1 defaults).

    Attributes
    ----------
    kn : float
        Normal stiffness K, N/m (7e6). With ``stiffness="per_area"`` it is the stiffness
        of a node whose share of the surface is ``reference_area``, and a node of area
        ``a`` has ``K a / reference_area``: the contact law is then a stiffness per unit
        area, ``kn / reference_area`` (N/m³), the same at any node spacing and image
        resolution. With ``"per_node"`` every penetrating node has ``kn`` (the paper's
        literal law, which stiffens as the nodes get denser). Between two grains each
        direction carries half of it (module docstring).
    ks : float
        Tangential stiffness, N/m (7e6), the same way; 0 disables friction.
    mu : float
        Coulomb friction coefficient grain–grain (0.4).
    mu_wall : float or None
        Friction coefficient grain–wall (>= 0); None → ``mu``.
    margin : float
        Extra detection distance added to ``R_i + R_j`` in the broad phase, m (0).
    skin : float or None
        Verlet skin of the candidate-pair list, m; None → 10 % of the smallest
        bounding radius. Larger: fewer rebuilds, more candidate pairs.
    stiffness : {"per_area", "per_node"}
        How a node's stiffness follows from ``kn``/``ks`` (see ``kn``).
    reference_area : float
        ``a_ref``, m² (:data:`REFERENCE_NODE_AREA`), for ``stiffness="per_area"``.
    """

    kn: float = 7.0e6
    ks: float = 7.0e6
    mu: float = 0.4
    mu_wall: float | None = None
    margin: float = 0.0
    skin: float | None = None
    stiffness: str = "per_area"
    reference_area: float = REFERENCE_NODE_AREA

    def __post_init__(self):
        for name in ("kn", "ks", "mu", "margin", "reference_area"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v) or v < 0.0:
                raise ValueError(f"ContactParams.{name} must be finite and >= 0, got {v!r}")
        for name in ("kn", "reference_area"):
            if getattr(self, name) == 0.0:
                raise ValueError(f"ContactParams.{name} must be > 0, got 0")
        for name in ("mu_wall", "skin"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v)
                                  or v < 0.0 or (name == "skin" and v == 0.0)):
                raise ValueError(f"ContactParams.{name} must be finite and {'> 0' if name == 'skin' else '>= 0'}, got {v!r}")
        if self.stiffness not in STIFFNESS_LAWS:
            raise ValueError(f"ContactParams.stiffness must be one of {STIFFNESS_LAWS}, got {self.stiffness!r}")

    @classmethod
    def from_material(cls, material, **overrides):
        """Parameters from a :class:`idem_yade.mechanics.scene.Material` (kn, ks, mu, mu_wall, stiffness), with overrides.

        An override of None (``mu_wall=None``) keeps the material's value.
        """
        kw = dict(kn=material.kn, ks=material.ks, mu=material.mu)
        for name in ("mu_wall", "stiffness"):
            if getattr(material, name, None) is not None:
                kw[name] = getattr(material, name)
        kw.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**kw)

    @property
    def wall_friction(self):
        """Friction coefficient on walls: ``mu_wall``, or ``mu`` when it is None."""
        return self.mu if self.mu_wall is None else self.mu_wall


@dataclass(frozen=True)
class NodeForces:
    """Forces of the penetrating nodes on one body at one step (world frame).

    Each penetrating node of a pair appears on both bodies: with force ``F`` on the
    body that owns the node and ``-F`` on the other, at the same point.

    Attributes
    ----------
    force : (K, 3) float
        Node force on this body (normal + tangential), N.
    point : (K, 3) float
        Point of application (the penetrating node), world frame, m.
    normal : (K, 3) float
        Unit contact normal pointing **into** this body (the direction the normal load
        pushes it).
    overlap : (K,) float
        Penetration depth δ of the node, m.
    other : (K,) int
        Id of the body or wall on the other side.
    is_wall : (K,) bool
        True where ``other`` is a wall.
    """

    force: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    overlap: np.ndarray
    other: np.ndarray
    is_wall: np.ndarray

    @property
    def n(self):
        return self.force.shape[0]


@dataclass(frozen=True)
class ContactPatches:
    """The contacts of one body: one patch per touching body or wall, or per connected
    spot of contact (docs/design.md §4–5; see :meth:`ContactResult.patches`).

    Attributes
    ----------
    other : (P,) int
        Id of the other body or wall.
    is_wall : (P,) bool
    force : (P, 3) float
        Sum of the node forces on this body, N.
    point : (P, 3) float
        Mean of the node points weighted by the node force magnitudes, world frame, m.
    normal : (P, 3) float
        Unit direction of the summed normal force on this body (pointing into it).
    n_nodes : (P,) int
        Number of penetrating nodes.
    max_overlap : (P,) float
        Largest node overlap, m.
    radius : (P,) float
        Spread of the patch's node points: the radius ``√(2 ⟨|p − p̄|²⟩)`` of the disc
        with the same second moment (p̄ their plain mean), m; 0 for one node (breakage
        raises it to a voxel).
    """

    other: np.ndarray
    is_wall: np.ndarray
    force: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    n_nodes: np.ndarray
    max_overlap: np.ndarray
    radius: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def n(self):
        return self.other.shape[0]


@dataclass(frozen=True)
class Overlap:
    """An overlap between two bodies or a body and a wall (see :meth:`ContactModel.overlaps`)."""

    a: int
    b: int
    b_is_wall: bool
    depth: float
    n_nodes: int


def spot_link_distance(node_spacing):
    """The distance (m) that links the contact nodes of one spot: ``2√3 × node_spacing``.

    Surface nodes are thinned to one per cubic cell of edge ``node_spacing``; two nodes
    in 26-neighbouring cells are at most ``2√3`` spacings apart, so the nodes of one
    contiguous spot are linked, and two spots farther apart than that stay two.
    """
    s = float(node_spacing)
    if not (math.isfinite(s) and s > 0.0):
        raise ValueError(f"node_spacing must be a finite length > 0 (m), got {node_spacing!r}")
    return 2.0 * math.sqrt(3.0) * s


def _split_spots(points, inv, others, link):
    """Relabel the nodes of each other body by connected spot (nodes closer than ``link``).

    Returns ``(inv, others)``: the new patch index of each node and the other id of
    each patch, patches numbered by (other id, first node of the spot).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = points.shape[0]
    pairs = cKDTree(points).query_pairs(link, output_type="ndarray")
    same = inv[pairs[:, 0]] == inv[pairs[:, 1]] if pairs.size else np.zeros(0, dtype=bool)
    pairs = pairs[same]
    graph = coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    # number the spots by their other id, then by their first node (deterministic)
    first = np.full(comp.max() + 1, n, dtype=np.int64)
    np.minimum.at(first, comp, np.arange(n))
    spot_other = np.empty(comp.max() + 1, dtype=np.int64)
    spot_other[comp] = inv
    order = np.lexsort((first, spot_other))
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return rank[comp], others[spot_other[order]]


@dataclass(frozen=True)
class ContactResult:
    """Result of one contact step; rows follow ``ids``, wall rows follow ``wall_ids``.

    Attributes
    ----------
    ids : (B,) int
    force : (B, 3) float
        Total contact force on each body, N.
    torque : (B, 3) float
        Total contact torque about each body's centroid, N·m.
    wall_ids : (W,) int
    wall_force : (W, 3) float
        Total force each wall receives from the grains, N (reaction of what it exerts).
    n_contact_nodes : int
        Number of penetrating nodes (springs) this step.
    n_queries : int
        Number of field evaluations (trilinear value + gradient) this step.
    n_pairs : int
        Candidate pairs (body–body and body–wall) in the current pair list.
    max_overlap : float
        Largest node overlap this step, m (0 without contact).
    has_details : bool
        Whether :meth:`node_forces` and :meth:`patches` are available
        (``compute(..., want_details=True)``).
    elastic_energy : float
        Energy stored in the contact springs at this step, J:
        ``Σ ½ k_n δ² + |F_t|² / (2 k_s)`` over the penetrating nodes.
    friction_dissipation : float
        Work dissipated by Coulomb slip during this step, J:
        ``Σ μ|F_n| (|F_t,trial| − μ|F_n|) / k_s`` over the nodes that slip.
    dt_critical : float
        Critical time step of the bodies in contact at this step, s:
        ``min_b sqrt(m_b* / k_b)`` (module docstring); ``inf`` without contact.
    """

    ids: np.ndarray
    force: np.ndarray
    torque: np.ndarray
    wall_ids: np.ndarray
    wall_force: np.ndarray
    n_contact_nodes: int
    n_queries: int
    n_pairs: int
    max_overlap: float
    has_details: bool = False
    _records: tuple | None = field(default=None, repr=False, compare=False)
    _cache: dict = field(default_factory=dict, repr=False, compare=False)
    elastic_energy: float = 0.0
    friction_dissipation: float = 0.0
    dt_critical: float = math.inf

    def _slot(self, body_id):
        if not self.has_details:
            raise ValueError("contact details were not kept: call compute(..., want_details=True)")
        slot_ids = self._records[2]
        hit = np.flatnonzero(slot_ids == int(body_id))
        if hit.size == 0:
            raise KeyError(f"no body with id {body_id} in this contact result")
        return int(hit[0])

    def node_forces(self, body_id):
        """:class:`NodeForces` on body ``body_id`` (needs ``want_details=True``)."""
        key = ("nodes", int(body_id))
        if key in self._cache:
            return self._cache[key]
        s = self._slot(body_id)
        rec_int, rec_flt, slot_ids, wall_ids = self._records
        own = rec_int[:, 0] == s
        oth = (rec_int[:, 1] == s) & (rec_int[:, 2] == 0)
        a = rec_flt[own]
        b = rec_flt[oth]
        kind = rec_int[own, 2]
        idx = rec_int[own, 1]
        other_own = np.empty(idx.size, dtype=np.int64)
        other_own[kind == 0] = slot_ids[idx[kind == 0]]
        other_own[kind == 1] = wall_ids[idx[kind == 1]]
        other_oth = slot_ids[rec_int[oth, 0]].astype(np.int64)
        out = NodeForces(
            force=np.concatenate([a[:, 0:3], -b[:, 0:3]]),
            point=np.concatenate([a[:, 3:6], b[:, 3:6]]),
            normal=np.concatenate([a[:, 6:9], -b[:, 6:9]]),
            overlap=np.concatenate([a[:, 9], b[:, 9]]),
            other=np.concatenate([other_own, other_oth]),
            is_wall=np.concatenate([rec_int[own, 2] == 1, np.zeros(int(oth.sum()), dtype=bool)]),
        )
        for arr in (out.force, out.point, out.normal, out.overlap, out.other, out.is_wall):
            arr.flags.writeable = False
        self._cache[key] = out
        return out

    def patches(self, body_id, *, link_distance=None):
        """:class:`ContactPatches` of body ``body_id`` (needs ``want_details=True``).

        With ``link_distance=None``, one patch per touching body or wall. With a
        distance (m), one patch per connected spot: the nodes of one pair are linked
        when closer than ``link_distance`` and each connected group is a patch, so a
        concave grain that touches one neighbour at two places gets two (breakage
        needs one load per spot: the mean of two spots can lie outside the grain).
        :func:`spot_link_distance` gives the distance that links nodes of neighbouring
        sampling cells. A patch's force is the sum of its node forces on this body, its
        point the mean of the node points weighted by the node force magnitudes.
        Patches are sorted by decreasing force magnitude (ties: as found).
        """
        link = None if link_distance is None else float(link_distance)
        if link is not None and not (math.isfinite(link) and link > 0.0):
            raise ValueError(f"link_distance must be a finite length > 0 (m) or None, got {link_distance!r}")
        key = ("patches", int(body_id), link)
        if key in self._cache:
            return self._cache[key]
        nf = self.node_forces(body_id)
        # Strategy: walls and bodies share one id space, so the other id alone names a patch.
        others, inv = np.unique(nf.other, return_inverse=True)
        inv = inv.reshape(-1)
        if link is not None and nf.n > 1:
            inv, others = _split_spots(nf.point, inv, others, link)
        p = others.size
        force = np.zeros((p, 3))
        np.add.at(force, inv, nf.force)
        mag = np.linalg.norm(nf.force, axis=1)
        wsum = np.zeros(p)
        np.add.at(wsum, inv, mag)
        point = np.zeros((p, 3))
        np.add.at(point, inv, nf.point * mag[:, None])
        point /= np.where(wsum > 0.0, wsum, 1.0)[:, None]
        fn = np.zeros((p, 3))
        np.add.at(fn, inv, nf.normal * (np.einsum("ij,ij->i", nf.force, nf.normal))[:, None])
        nrm = np.linalg.norm(fn, axis=1, keepdims=True)
        normal = fn / np.where(nrm > 0.0, nrm, 1.0)
        n_nodes = np.bincount(inv, minlength=p).astype(np.int64)
        max_overlap = np.zeros(p)
        np.maximum.at(max_overlap, inv, nf.overlap)
        is_wall = np.zeros(p, dtype=bool)
        is_wall[inv] = nf.is_wall
        centre = np.zeros((p, 3))
        np.add.at(centre, inv, nf.point)
        centre /= np.maximum(n_nodes, 1)[:, None]
        m2 = np.zeros(p)
        np.add.at(m2, inv, np.sum((nf.point - centre[inv]) ** 2, axis=1))
        radius = np.sqrt(2.0 * m2 / np.maximum(n_nodes, 1))
        order = np.argsort(-np.linalg.norm(force, axis=1), kind="stable")
        out = ContactPatches(
            other=others[order].astype(np.int64),
            is_wall=is_wall[order],
            force=force[order],
            point=point[order],
            normal=normal[order],
            n_nodes=n_nodes[order],
            max_overlap=max_overlap[order],
            radius=radius[order],
        )
        self._cache[key] = out
        return out

    def pairs(self):
        """(M, 2) int: touching pairs ``(a, b)``: ``a`` a body, ``b`` a body (``a < b``) or a wall."""
        if not self.has_details:
            raise ValueError("contact details were not kept: call compute(..., want_details=True)")
        rec_int, _, slot_ids, wall_ids = self._records
        if rec_int.shape[0] == 0:
            return np.zeros((0, 2), dtype=np.int64)
        body = rec_int[:, 2] == 0
        a = slot_ids[rec_int[:, 0]]
        b = np.empty_like(a)
        b[body] = slot_ids[rec_int[body, 1]]
        b[~body] = wall_ids[rec_int[~body, 1]]
        lo = np.where(body, np.minimum(a, b), a)
        hi = np.where(body, np.maximum(a, b), b)
        return np.unique(np.stack([lo, hi], axis=1).astype(np.int64), axis=0)

    def stress_tensors(self, centroids, volumes):
        """Average stress (Eq. 10) of every body at once, from the node forces on it.

        ``σ_b = (1/V_b) Σ_n sym(f_n ⊗ (p_n − c_b))`` over the node forces on body ``b`` as
        :meth:`node_forces` gives them (the springs of its own nodes and, with the
        opposite force, those of the other body's nodes inside it): the same tensor as
        :func:`idem_yade.breakage.stress.stress_tensor` of ``node_forces(id)``, summed in
        another order.

        Parameters
        ----------
        centroids : (B, 3) float
            World centroids of the bodies, rows in :attr:`ids` order, m.
        volumes : (B,) float
            m³.

        Returns
        -------
        (B, 3, 3) float
            Pa; zero for a body without contact. Needs ``want_details=True``.
        """
        if not self.has_details:
            raise ValueError("contact details were not kept: call compute(..., want_details=True)")
        rec_int, rec_flt, slot_ids, _ = self._records
        nb = slot_ids.size
        c = np.asarray(centroids, dtype=np.float64).reshape(nb, 3)
        v = np.asarray(volumes, dtype=np.float64).reshape(nb)
        # Strategy: each record acts on its owner (+f) and, between bodies, on the other (-f)
        own = rec_int[:, 0]
        body = rec_int[:, 2] == 0
        slots = np.concatenate([own, rec_int[body, 1]])
        f = np.concatenate([rec_flt[:, 0:3], -rec_flt[body, 0:3]])
        r = np.concatenate([rec_flt[:, 3:6], rec_flt[body, 3:6]]) - c[slots]
        out = np.zeros((nb, 3, 3))
        for a in range(3):
            for b in range(3):
                out[:, a, b] = np.bincount(slots, weights=f[:, a] * r[:, b], minlength=nb)
        out = 0.5 * (out + np.transpose(out, (0, 2, 1)))
        return out / v[:, None, None]

    def coordination_number(self, *, mechanical=False):
        """Grain–grain contacts per grain (walls left out); see :func:`coordination_number`."""
        pairs = self.pairs()
        walls = np.isin(pairs[:, 1], self.wall_ids)
        return coordination_number(pairs, walls, self.ids.size, mechanical=mechanical)


# =======================================================================================


def node_areas(particle):
    """Each surface node's share of the grain's surface area, m² (docs/design.md §4).

    The surface is the full-resolution marching-cubes surface of the particle's smoothed
    field (:meth:`~idem_yade.particles.particle.ImageParticle.surface_mesh`); each
    triangle's area goes to the node nearest to its centroid, so the shares add up to the
    surface area exactly and ``Σ_p a_p δ_p`` is a quadrature of ``∫ δ dA``. A node that
    is nearest to no centroid (at 1-voxel spacing, where nodes are about as dense as the
    triangles: 1 of a 10-voxel sphere's 325 nodes, 16 of a 48-voxel sphere's 6,902) takes
    the triangle whose centroid is nearest to it (of at least half the median triangle's
    area: not a sliver) from the node that had it (one that keeps another), so that every
    node has a share.

    Strategy: a node without a share has no stiffness, so nothing pushes it out of a wall
    or a grain (issue 27: the graded oedometer pack ended with such a node 2 µm behind a
    side wall). Only those nodes and the neighbours they take a triangle from change: at
    2-voxel spacing and coarser no node is without a share, and the shares are those of
    the centroid rule exactly. (Cutting every triangle into ninths, each to its nearest
    node, also leaves no node without a share and follows the nodes' Voronoi cells more
    closely, but it moves every node's share and with it the few-node contacts of the
    first fracture, whose plate travel is not converged: docs/validation.md, issue 27.)

    Parameters
    ----------
    particle : ImageParticle

    Returns
    -------
    (N,) float
        In the order of ``particle.nodes``; every share > 0.
    """
    verts, faces = particle.surface_mesh("body")
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    centres = tri.mean(axis=1)
    _, nearest = cKDTree(particle.nodes).query(centres)
    n = particle.n_nodes
    count = np.bincount(nearest, minlength=n)
    empty = np.flatnonzero(count == 0)
    if empty.size:
        tree = cKDTree(centres)
        k = min(16, centres.shape[0])
        _, cand = tree.query(particle.nodes[empty], k=k)
        big = 0.5 * float(np.median(area))  # (not a sliver: marching cubes makes some)
        for node, tris in zip(empty, np.atleast_2d(cand)):
            ok = [t for t in tris if count[nearest[t]] > 1]
            if not ok:
                continue
            t = next((t for t in ok if area[t] >= big), ok[0])
            count[nearest[t]] -= 1
            count[node] += 1
            nearest[t] = node
    return np.bincount(nearest, weights=area, minlength=n)


def surface_area(particle):
    """The area of the particle's marching-cubes surface, m² (the sum of :func:`node_areas`)."""
    verts, faces = particle.surface_mesh("body")
    tri = verts[faces]
    return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())


def effective_mass(particle):
    """Smallest effective mass of a point spring on the particle's surface, kg.

    ``m* = (1/m + R²/I_min)⁻¹``, ``R`` the bounding radius: the inverse of the largest
    compliance ``1/m + |r × e|²/I`` of a point at ``|r| <= R`` pushed along any ``e``.
    A spring of stiffness ``k`` on it oscillates at most at ``sqrt(k / m*)``.
    """
    return 1.0 / (1.0 / particle.mass + particle.bounding_radius**2 / float(np.min(particle.inertia)))


def critical_timestep(particles, kn, ks=None, *, stiffness="per_area", reference_area=REFERENCE_NODE_AREA):
    """Bound on the critical time step of node-spring contacts, s (every node in contact).

    ``min_i sqrt(m_i* / (k Σ_p w_p))`` with ``k = max(kn, ks)``, ``m_i*`` the
    :func:`effective_mass` and ``w_p`` the node weights (``a_p / reference_area`` with
    ``stiffness="per_area"``, 1 per node with ``"per_node"``); the same as
    :meth:`ContactModel.critical_timestep`.

    Parameters
    ----------
    particles : sequence of ImageParticle
    kn, ks : float
        Stiffnesses K, N/m (:class:`ContactParams`).
    stiffness : {"per_area", "per_node"}
    reference_area : float
        m².

    Returns
    -------
    float
        ``inf`` for no particles.
    """
    particles = list(particles)
    k = float(kn) if ks is None else max(float(kn), float(ks))
    if not (math.isfinite(k) and k > 0.0):
        raise ValueError(f"stiffness must be finite and > 0, got kn={kn!r}, ks={ks!r}")
    if stiffness not in STIFFNESS_LAWS:
        raise ValueError(f"stiffness must be one of {STIFFNESS_LAWS}, got {stiffness!r}")
    dt = math.inf
    for p in particles:
        if not (p.mass > 0.0):
            raise ValueError(f"particle mass must be > 0, got {p.mass!r}")
        w = surface_area(p) / reference_area if stiffness == "per_area" else float(p.n_nodes)
        dt = min(dt, math.sqrt(effective_mass(p) / (k * w)))
    return dt


def coordination_number(pairs, is_wall, n_grains, *, mechanical=False):
    """Mean number of grain–grain contacts per grain; contacts with walls are left out.

    Parameters
    ----------
    pairs : (C, 2) int
        Touching pairs (each pair once), as :meth:`ContactResult.pairs` or a snapshot's
        ``contact_pairs``; for a grain–wall contact the second id is the wall.
    is_wall : (C,) bool
        True where the pair is a grain and a wall.
    n_grains : int
        Number of grains (those without any contact count too).
    mechanical : bool
        Thornton's (2000) mechanical coordination number ``(2 C − N1) / (N − N0 − N1)``:
        grains with fewer than two grain contacts (rattlers, N0 with none and N1 with
        one) are left out, with their contacts.

    Returns
    -------
    float
        ``2 C / N`` (or the mechanical one); 0 for no grains or no contacts.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    is_wall = np.asarray(is_wall, dtype=bool).reshape(-1)
    if is_wall.shape[0] != pairs.shape[0]:
        raise ValueError(f"is_wall has {is_wall.shape[0]} entries for {pairs.shape[0]} pairs")
    n = int(n_grains)
    if n < 0:
        raise ValueError(f"n_grains must be >= 0, got {n_grains!r}")
    gg = pairs[~is_wall]
    if gg.size:
        gg = np.unique(np.sort(gg, axis=1), axis=0)
    c = gg.shape[0]
    if n == 0 or c == 0:
        return 0.0
    if not mechanical:
        return 2.0 * c / n
    _, counts = np.unique(gg.ravel(), return_counts=True)
    n1 = int(np.count_nonzero(counts == 1))
    n0 = n - counts.size
    rest = n - n0 - n1
    return (2.0 * c - n1) / rest if rest > 0 else 0.0
