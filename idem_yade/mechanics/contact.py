"""Node-to-surface contacts of image-based particles with each other and with plane walls (paper §2.1.2–2.1.3, Eqs. 1, 4–9).

Contract: :class:`ContactModel` holds the particles (shape only) and the tangential
spring histories; every call of :meth:`ContactModel.compute` takes the bodies' world
state as arrays and returns a frozen :class:`ContactResult` with the force and torque
on each body, the force received by each wall and, on request, the node forces and
contact patches that breakage needs. Units are SI; everything returned is in the
world frame.

The law (DESIGN.md §4), for a node ``p`` of body ``j`` and the field ``D_i`` of body
``i`` (``D > 0`` inside):

- overlap ``δ = D_i(p) > 0``; contact normal ``n = -∇D_i/|∇D_i|`` (outward of ``i``, Eq. 1);
- node stiffnesses ``k_n = K_n w_p / 2`` and ``k_s = K_s w_p / 2``, with the node's weight
  ``w_p = a_p / a_ref`` (``stiffness="per_area"``, the default): ``a_p`` the node's share
  of the surface area (:func:`node_areas`), ``a_ref`` the area per node at the reference
  sampling (:data:`REFERENCE_NODE_AREA`: 2-voxel spacing on a 48-voxel, 0.75 mm grain,
  where Table 1's K is reproduced), so that a contact's force–overlap law does not
  depend on the node spacing or the image resolution; ``w_p = 1`` with
  ``stiffness="per_node"`` (the paper's K per penetrating node). The halving: both
  directions are evaluated (nodes of ``j`` in ``i`` and nodes of ``i`` in ``j``), each
  sees the whole overlap, so each carries half, and the pair has Eq. 4's stiffness
  whichever body's nodes see it. Against a wall (one direction) ``k = K w_p``;
- normal force on ``j``: ``F_n = k_n δ n`` (Eq. 5), ``-F_n`` on ``i`` at the same point;
- relative velocity at ``p`` including rotation (Eq. 7),
  ``v = (v_j + ω_j × (p - x_j)) - (v_i + ω_i × (p - x_i))``, tangential part
  ``v_t = v - (v·n) n``;
- tangential force: the history ``F_t`` of this (pair, node) is first turned with the
  contact frame, keeping its magnitude — by the rotation that takes the previous normal
  onto ``n`` (the tilt, Eq. 6) and about ``n`` by ``dt n·(ω_i + ω_j)/2`` (the spin, as
  YADE's ``ScGeom``) — then ``F_t ← F_t - k_s v_t dt``, then capped at ``μ |F_n|``
  (Coulomb); a node that leaves contact forgets its history;
- torques about the centroids (Eqs. 8–9): ``(p - x_j) × F`` on ``j``, ``-(p - x_i) × F``
  on ``i``;
- energies (for the energy account): the elastic energy of the springs,
  ``Σ ½ k_n δ² + |F_t|² / (2 k_s)``, and the work of Coulomb slip during the step,
  ``Σ μ|F_n| (|F_t,trial| − μ|F_n|) / k_s`` over the slipping nodes (J).

Walls are planes: a node behind a wall's plane penetrates by its depth, the normal is the
wall's, the same law applies with the wall's velocity and friction ``mu_wall``.

What the per-area law resolves (measured, tests/test_contact.py and
benchmarks/bench_convergence.py): ``Σ_p k_p δ_p`` is a quadrature of ``(K/a_ref) ∫ δ dA``,
exact once a contact's patch spans several nodes — a 0.75 mm sphere pressed 10–20 µm
deep gives the same force within 2–3 % at 1-, 2- and 4-voxel spacings and at 48 and 96
voxels. A patch smaller than one node's share (a few µm of overlap at 4-voxel spacing) is
carried by one or two nodes standing for their whole share, so it is stiffer than the
area law; a node spacing given in metres (the set-ups' ``node_spacing``) keeps that error
the same at every image resolution. Between grains the depth is read from the smoothed
field, whose gradient is about 0.9 near a voxel surface at every resolution, so a
grain–grain overlap reads about 10 % short of the geometric depth (a wall's is exact).

A fragment (:meth:`ContactModel.replace_body`) inherits the tangential histories of the
parent's nodes it keeps, and its share of the histories of the neighbours' nodes that
touched the parent where the fragment now is.

Time step (DESIGN.md §4): every step also gives each body's summed node stiffness
``k_b = Σ max(k_n, k_s)`` over the springs acting on it, and the critical step
``dt_c = min_b sqrt(m_b* / k_b)`` of the bodies in contact, with
``m_b* = (1/m_b + R_b²/I_min,b)⁻¹`` the smallest effective mass of a spring at the
body's bounding radius (translation and rotation together).
:mod:`idem_yade.mechanics.timestep` turns it into the step the hosts integrate with.

Strategy (speed): the whole narrow phase of one step is one numba call over packed
arrays (all bodies' nodes concatenated, all fields in one pool). Candidate pairs come
from bounding spheres with a Verlet skin and are rebuilt only when some body or wall has
moved or turned by more than half the skin; each body's nodes are grouped in small
clusters (bounding spheres in the body frame), and a cluster is only visited when its
sphere can reach the other body's surface — tested on the other body's distance field
with its Lipschitz bound, or on the wall plane.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.spatial import cKDTree

from ..particles.particle import ImageParticle
from ._contact_kernel import (_BAD_BODY, _BAD_WALL, _NO_STAMP, _REBUILD, F_DISSIPATION, F_DT_CRIT, F_ELASTIC,
                              F_MAX_OVERLAP, N_FPAR, POUT, _contact_kernel, _contact_kernel_parallel, _live_slabs)

__all__ = [
    "REFERENCE_NODE_AREA",
    "STIFFNESS_LAWS",
    "ContactParams",
    "ContactModel",
    "ContactResult",
    "ContactPatches",
    "NodeForces",
    "Overlap",
    "critical_timestep",
    "coordination_number",
    "effective_mass",
    "node_areas",
    "spot_link_distance",
]

log = logging.getLogger(__name__)

#: Default :attr:`ContactModel.parallel_pairs`.
PARALLEL_PAIRS = 1500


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
    spot of contact (DESIGN.md §4–5; see :meth:`ContactResult.patches`).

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
# per-body geometry prepared once
# =======================================================================================


class _Geometry:
    """A particle's nodes grouped in clusters, its field flattened and its constants."""

    __slots__ = ("particle", "nodes", "perm", "cl_center", "cl_radius", "cl_count", "field", "shape",
                 "goff", "inv_h", "lipschitz", "radius", "area", "m_eff")

    def __init__(self, particle, leaf, area=None):
        self.particle = particle
        nodes = np.asarray(particle.nodes, dtype=np.float64)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or nodes.shape[0] == 0:
            raise ValueError(f"particle has no surface nodes (shape {nodes.shape})")
        perm, counts = _kd_clusters(nodes, leaf)
        self.perm = perm
        self.nodes = np.ascontiguousarray(nodes[perm])
        self.area = np.ascontiguousarray((node_areas(particle) if area is None else area)[perm])
        self.m_eff = effective_mass(particle)
        starts = np.r_[0, np.cumsum(counts)[:-1]]
        centers = np.add.reduceat(self.nodes, starts, axis=0) / counts[:, None]
        d = np.linalg.norm(self.nodes - np.repeat(centers, counts, axis=0), axis=1)
        self.cl_center = centers
        self.cl_radius = np.maximum.reduceat(d, starts) * (1.0 + 1e-12) + 1e-15
        self.cl_count = counts
        fld = np.ascontiguousarray(particle.field, dtype=np.float64)
        self.field = fld.ravel()
        self.shape = fld.shape
        h = float(particle.voxel_size)
        self.inv_h = 1.0 / h
        self.goff = np.asarray(particle.centroid, dtype=np.float64) - np.asarray(particle.field_origin, dtype=np.float64)
        # Strategy: inside a cell the trilinear gradient's component a is a convex
        # combination of the cell's edge differences along a, so |∇D| <= sqrt(Σ_a M_a²)
        # with M_a the largest |difference| along a over the grid, divided by h.
        m = [float(np.abs(np.diff(fld, axis=a)).max()) for a in range(3)]
        self.lipschitz = math.sqrt(sum(x * x for x in m)) / h
        # the trilinear zero level may bulge a little beyond the marching-cubes vertices
        # between them: one voxel of margin keeps the sphere tests conservative
        self.radius = float(max(particle.bounding_radius, np.linalg.norm(nodes, axis=1).max())) + h


def node_areas(particle):
    """Each surface node's share of the grain's surface area, m² (DESIGN.md §4).

    The surface is the full-resolution marching-cubes surface of the particle's smoothed
    field (:meth:`~idem_yade.particles.particle.ImageParticle.surface_mesh`); each
    triangle's area goes to the node nearest to its centroid, so the shares add up to the
    surface area exactly and ``Σ_p a_p δ_p`` is a quadrature of ``∫ δ dA``.

    Parameters
    ----------
    particle : ImageParticle

    Returns
    -------
    (N,) float
        In the order of ``particle.nodes``; a node nearest to no triangle gets 0.
    """
    verts, faces = particle.surface_mesh("body")
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    _, nearest = cKDTree(particle.nodes).query(tri.mean(axis=1))
    return np.bincount(nearest, weights=area, minlength=particle.n_nodes)


def effective_mass(particle):
    """Smallest effective mass of a point spring on the particle's surface, kg.

    ``m* = (1/m + R²/I_min)⁻¹``, ``R`` the bounding radius: the inverse of the largest
    compliance ``1/m + |r × e|²/I`` of a point at ``|r| <= R`` pushed along any ``e``.
    A spring of stiffness ``k`` on it oscillates at most at ``sqrt(k / m*)``.
    """
    return 1.0 / (1.0 / particle.mass + particle.bounding_radius**2 / float(np.min(particle.inertia)))


def _pair_key(kind, a, b):
    """One int64 for the pair key ``(kind, id a, id b)`` (ids below 2**31)."""
    return (int(kind) << 62) | (int(a) << 31) | int(b)


def _pair_keys(kind, a, b):
    """:func:`_pair_key` of arrays."""
    return (np.asarray(kind, np.int64) << 62) | (np.asarray(a, np.int64) << 31) | np.asarray(b, np.int64)


def _key_tuple(key):
    """The ``(kind, id a, id b)`` of an int key."""
    return (key >> 62, (key >> 31) & 0x7FFFFFFF, key & 0x7FFFFFFF)


def _kd_clusters(points, leaf):
    """Split points recursively at the median of their longest extent until <= leaf per group.

    Returns the permutation that lists the groups one after the other, and the group sizes.
    """
    groups = []
    stack = [np.arange(points.shape[0])]
    while stack:
        idx = stack.pop()
        if idx.size <= leaf:
            groups.append(idx)
            continue
        pts = points[idx]
        axis = int(np.argmax(pts.max(axis=0) - pts.min(axis=0)))
        order = np.argsort(pts[:, axis], kind="stable")
        half = idx.size // 2
        stack.append(idx[order[half:]])
        stack.append(idx[order[:half]])
    return np.concatenate(groups), np.array([g.size for g in groups], dtype=np.int64)


_F64 = np.dtype(np.float64)


def _as_rows(x, shape, name):
    """float64 C-contiguous array of exactly ``shape`` (fast path when it already is)."""
    if type(x) is np.ndarray and x.dtype is _F64 and x.shape == shape and x.flags.c_contiguous:
        return x
    a = np.ascontiguousarray(x, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return a


# =======================================================================================
# the model
# =======================================================================================


class ContactModel:
    """Contacts between image-based particles and plane walls, with tangential histories.

    Parameters
    ----------
    params : ContactParams, optional
        Contact law parameters (Table 1 defaults).
    leaf_size : int, keyword-only
        Nodes per cluster of the node prefilter (speed only, not results).

    Usage (one host step)::

        model = ContactModel(ContactParams())
        model.add_body(7, particle); model.add_wall(100, normal=(0, 0, 1))
        ids = model.ids                      # row order; same object until bodies change
        res = model.compute(ids, pos, quat, vel, angvel, wall_pos, wall_vel, dt)
        res.force, res.torque, res.wall_force
        # per-step fast path (rows in model.ids order, float64 C arrays; buffers reused):
        force, torque, wall_force = model.compute_forces(pos, quat, vel, angvel, wall_pos, wall_vel, dt)
        # every N steps, for breakage:
        res = model.compute(ids, ..., want_details=True); res.patches(id); res.node_forces(id)
    """

    _F64_0x3 = np.zeros((0, 3))

    def __init__(self, params=None, *, leaf_size=24, temporal_culling=True):
        if params is None:
            params = ContactParams()
        if not isinstance(params, ContactParams):
            raise TypeError(f"params must be a ContactParams, got {type(params).__name__}")
        self._params = params
        #: skip nodes that cannot have reached the other body since they were last found
        #: outside it (exact: a bound on their motion from the states); off only to test it
        self.temporal_culling = bool(temporal_culling)
        #: from this many candidate pairs on, a step runs on all of numba's threads
        #: (``numba.set_num_threads``); below, one thread (measured: 125 grains, 661 pairs,
        #: are a little slower on two threads; 1,000 grains, 5,328 pairs, 1.8× faster).
        #: The results are the same either way.
        self.parallel_pairs = PARALLEL_PAIRS
        self.leaf_size = int(leaf_size)
        if self.leaf_size < 1:
            raise ValueError(f"leaf_size must be >= 1, got {leaf_size!r}")
        self._geoms = {}  # id -> _Geometry, insertion order = row order
        self._walls = {}  # id -> normal
        self._hist = {}  # pair key -> (hist (n, 6), stamp (n,)) kept across repacks
        self._areas = {}  # id(particle) -> (particle, node areas): computed once per particle
        self._frag_pose = {}  # fragment id -> (pos, rot) it had as part of its parent at the last step
        self._pending = None  # row order of the live pair table when bodies were replaced (incremental update)
        #: update the pair list around replaced or removed bodies instead of rebuilding it
        #: (the same contacts either way; off only to test it)
        self.incremental_updates = True
        #: pair-list updates around replaced bodies (instead of a rebuild)
        self.n_updates = 0
        self._step = 0
        self._dirty = True
        self._pairs_valid = False
        self._ids = np.zeros(0, dtype=np.int64)
        self._wall_ids = np.zeros(0, dtype=np.int64)
        self._ids.flags.writeable = False
        self._wall_ids.flags.writeable = False
        self.n_rebuilds = 0

    @property
    def params(self):
        """The :class:`ContactParams` (fixed for the model's life)."""
        return self._params

    # ------------------------------------------------------------------ bodies and walls
    def add_body(self, id, particle):
        """Register body ``id`` (int, unique among bodies and walls) with its :class:`ImageParticle`."""
        id = int(id)
        if id in self._geoms or id in self._walls:
            raise ValueError(f"id {id} is already registered")
        if not isinstance(particle, ImageParticle):
            raise TypeError(f"particle must be an ImageParticle, got {type(particle).__name__}")
        self._geoms[id] = self._geometry(particle)
        self._structure_changed()

    def _geometry(self, particle):
        hit = self._areas.get(id(particle))
        if hit is None or hit[0] is not particle:
            hit = (particle, node_areas(particle))
            self._areas[id(particle)] = hit
        return _Geometry(particle, self.leaf_size, hit[1])

    def _forget_areas(self):
        used = {id(g.particle) for g in self._geoms.values()}
        self._areas = {k: v for k, v in self._areas.items() if k in used}

    def remove_body(self, id):
        """Forget body ``id`` and every tangential history it takes part in."""
        id = int(id)
        if id not in self._geoms:
            raise KeyError(f"no body with id {id}")
        if self._dirty or not self._pairs_valid or not self.incremental_updates:
            self._save_history()
        del self._geoms[id]
        self._hist = {k: v for k, v in self._hist.items() if id not in (k[1], k[2])}
        self._frag_pose.pop(id, None)
        self._forget_areas()
        self._structure_changed(incremental=True)

    def add_wall(self, id, normal):
        """Register plane wall ``id`` with its unit ``normal`` towards the grains (fixed)."""
        id = int(id)
        if id in self._geoms or id in self._walls:
            raise ValueError(f"id {id} is already registered")
        n = np.asarray(normal, dtype=np.float64).reshape(-1)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0.0:
            raise ValueError(f"wall normal must be a finite non-zero 3-vector, got {normal!r}")
        self._walls[id] = n / np.linalg.norm(n)
        self._structure_changed()

    def remove_wall(self, id):
        id = int(id)
        if id not in self._walls:
            raise KeyError(f"no wall with id {id}")
        self._save_history()
        del self._walls[id]
        self._hist = {k: v for k, v in self._hist.items() if not (k[0] == 1 and k[2] == id)}
        self._structure_changed()

    def particle(self, id):
        """The :class:`ImageParticle` of body ``id``."""
        return self._geoms[int(id)].particle

    def _structure_changed(self, *, incremental=False):
        """Bodies or walls changed: the packed arrays and the pair list follow at the next step.

        ``incremental`` (bodies removed or replaced, the live list valid): the list is
        updated around the changed bodies (:meth:`_apply_pending`); otherwise rebuilt.
        """
        if incremental and self.incremental_updates and not self._dirty and self._pairs_valid:
            if self._pending is None:
                self._pending = self._ids  # the row order the live pair table refers to
        else:
            self._save_history()
            self._dirty = True
            self._pairs_valid = False
            self._pending = None
        self._ids = np.fromiter(self._geoms.keys(), dtype=np.int64, count=len(self._geoms))
        self._wall_ids = np.fromiter(self._walls.keys(), dtype=np.int64, count=len(self._walls))
        self._ids.flags.writeable = False
        self._wall_ids.flags.writeable = False

    @property
    def ids(self):
        """(B,) int64 body ids in row order (read-only; the same object until a body is added or removed)."""
        return self._ids

    @property
    def wall_ids(self):
        """(W,) int64 wall ids in row order (read-only)."""
        return self._wall_ids

    @property
    def n_nodes(self):
        """Total number of surface nodes of the registered bodies."""
        return int(sum(g.nodes.shape[0] for g in self._geoms.values()))

    # ------------------------------------------------------------------ checkpoints
    #: Attributes that :meth:`set_state` does not restore: the configuration, the
    #: registered shapes and everything :meth:`_repack` derives from them (packed
    #: geometry, parameters, per-step output buffers). Every other attribute of the
    #: model is state carried from step to step and is saved by :meth:`get_state`.
    _NOT_STATE = frozenset({
        "_params", "leaf_size", "_geoms", "_walls", "_ids", "_wall_ids", "_bint", "_bflt", "_axes", "_nodes",
        "_cl", "_cl_node", "_pool", "_wall_normal", "_radius", "_rot", "_force", "_torque", "_wall_force",
        "_ipar", "_info", "_fpar", "_skin", "_areas", "_store", "_place", "_pending", "_caps",
    })
    #: Per-step scratch buffers: only their sizes are state (the kernel writes into them).
    _SCRATCH = {"_rec_int": np.int64, "_rec_flt": np.float64, "_pout": np.float64}

    def get_state(self):
        """The model's state between two steps, as plain values and arrays (copies), for a checkpoint.

        Generic over the model's attributes: everything but :attr:`_NOT_STATE` — the
        tangential histories (per pair and node, live and saved), the candidate-pair
        list, the temporal-culling bounds, the Verlet reference states, the step
        counter — plus the body and wall ids in row order. :meth:`set_state` on a model
        holding the same bodies and walls (same ids, same order, same particles)
        continues bit for bit.
        """
        import copy

        out = {k: copy.deepcopy(v) for k, v in vars(self).items() if k not in self._NOT_STATE and k not in self._SCRATCH}
        out["scratch_shapes"] = {k: list(getattr(self, k).shape) for k in self._SCRATCH if hasattr(self, k)}
        out["ids"] = np.array(self._ids)
        out["wall_ids"] = np.array(self._wall_ids)
        return out

    def set_state(self, state):
        """Restore :meth:`get_state`'s state; the same bodies and walls must be registered, in the same order."""
        import copy

        state = dict(state)
        ids, wall_ids = np.asarray(state.pop("ids")), np.asarray(state.pop("wall_ids"))
        scratch = state.pop("scratch_shapes", {})
        if not (np.array_equal(ids, self._ids) and np.array_equal(wall_ids, self._wall_ids)):
            raise ValueError(
                f"the contact state is for bodies {ids.tolist()} and walls {wall_ids.tolist()}; this model holds "
                f"bodies {self._ids.tolist()} and walls {self._wall_ids.tolist()}"
            )
        if not state.get("_dirty", True) and self._dirty:
            self._repack()  # the packed geometry the live state refers to
        for k in [k for k in vars(self) if k not in self._NOT_STATE and k not in self._SCRATCH and k not in state]:
            delattr(self, k)
        for k, v in state.items():
            setattr(self, k, copy.deepcopy(v))
        for k, shape in scratch.items():
            setattr(self, k, np.zeros(tuple(shape), dtype=self._SCRATCH[k]))

    def reset_history(self):
        """Set every tangential spring to zero."""
        self._hist = {}
        if not self._dirty and self._pairs_valid:
            self._stamp[:] = _NO_STAMP
            self._histbuf[:] = 0.0

    # ------------------------------------------------------------------ packing
    def _store_geometry(self, g):
        """Append ``g``'s nodes, clusters and field to the persistent packed arrays; returns its offsets.

        Strategy (incremental updates): the big packed arrays (every body's nodes, clusters
        and field) only grow, by whole bodies appended at their end, with room to spare, so a
        breakage copies the fragments' data and not everyone's; a removed body leaves a hole
        that :meth:`_repack` squeezes out once holes are half the arrays. Bodies of one
        particle object (copies of one grain image) share one copy.
        """
        st = self._store
        nn = g.nodes.shape[0]
        nc = g.cl_count.size
        nf = g.field.size
        need = {"nodes": st["n_nodes"] + nn, "cl": st["n_cl"] + nc, "pool": st["n_pool"] + nf}
        for name, n in need.items():
            arr = st[name]
            if arr.shape[0] < n:
                grown = np.zeros((max(n, int(1.5 * arr.shape[0]) + 16),) + arr.shape[1:], dtype=arr.dtype)
                grown[: arr.shape[0]] = arr
                st[name] = grown
                if name == "cl":
                    nodes_of = np.zeros((grown.shape[0], 2), dtype=np.int64)
                    nodes_of[: st["cl_node"].shape[0]] = st["cl_node"]
                    st["cl_node"] = nodes_of
        n0, c0, f0 = st["n_nodes"], st["n_cl"], st["n_pool"]
        w = g.area / self.params.reference_area if self.params.stiffness == "per_area" else np.ones(nn)
        st["nodes"][n0:n0 + nn, :3] = g.nodes
        st["nodes"][n0:n0 + nn, 3] = w
        st["cl"][c0:c0 + nc, :3] = g.cl_center
        st["cl"][c0:c0 + nc, 3] = g.cl_radius
        ends = n0 + np.cumsum(g.cl_count)
        st["cl_node"][c0:c0 + nc, 0] = ends - g.cl_count
        st["cl_node"][c0:c0 + nc, 1] = ends
        st["pool"][f0:f0 + nf] = g.field
        st["n_nodes"], st["n_cl"], st["n_pool"] = n0 + nn, c0 + nc, f0 + nf
        place = (n0, nn, c0, nc, f0, nf)
        row = (*g.goff, g.inv_h, g.lipschitz, g.radius, g.m_eff)
        self._place[id(g.particle)] = (g.particle, place, row, np.asarray(g.particle.axes, dtype=np.float64))
        return place

    def _new_store(self):
        self._store = {"nodes": np.zeros((0, 4)), "cl": np.zeros((0, 4)), "cl_node": np.zeros((0, 2), dtype=np.int64),
                       "pool": np.zeros(1), "n_nodes": 0, "n_cl": 0, "n_pool": 0}
        self._place = {}

    def _repack(self):
        """Pack every body (:meth:`_pack_bodies`) and start a new pair list."""
        self._pack_bodies()
        self._reset_pairs()
        self._dirty = False
        self._pairs_valid = False
        self._pending = None

    def _pack_bodies(self, *, keep_skin=False):
        """The per-body packed arrays in row order, and the persistent node/cluster/field arrays.

        ``keep_skin``: keep the Verlet skin of the live pair list (or a smaller one), as an
        incremental update must.
        """
        geoms = list(self._geoms.values())
        nb = len(geoms)
        if not hasattr(self, "_store"):
            self._new_store()
        # squeeze the holes of removed bodies out once they are half the field pool
        live = {id(g.particle) for g in geoms}
        self._place = {k: v for k, v in self._place.items() if k in live}
        used = sum(v[1][5] for v in self._place.values())
        if self._store["n_pool"] > 2 * max(used, 1) + 1024:
            self._new_store()
        # Strategy: each particle's rows are made once, when it is stored; a repack stacks them
        bint, bflt, axes = [], [], []
        for g in geoms:
            hit = self._place.get(id(g.particle))
            if hit is None or hit[0] is not g.particle:
                self._store_geometry(g)
                hit = self._place[id(g.particle)]
            n0, nn, c0, nc, f0, nf = hit[1]
            bint.append((n0, n0 + nn, c0, c0 + nc, f0, *g.shape))
            bflt.append(hit[2])
            axes.append(hit[3])
        self._bint = np.array(bint, dtype=np.int64).reshape(nb, 8)
        self._bflt = np.array(bflt, dtype=np.float64).reshape(nb, 7)
        self._axes = np.array(axes, dtype=np.float64).reshape(nb, 3, 3)
        st = self._store
        # nodes: body-frame position and stiffness weight (one array: one kernel argument);
        # views of the persistent arrays (C-contiguous prefixes)
        self._nodes = st["nodes"][: st["n_nodes"]]
        self._cl = st["cl"][: st["n_cl"]]
        self._cl_node = st["cl_node"][: st["n_cl"]]
        self._pool = st["pool"][: max(st["n_pool"], 1)]
        nw = len(self._walls)
        self._wall_normal = np.ascontiguousarray(np.array(list(self._walls.values())).reshape(nw, 3))
        self._radius = self._bflt[:, 5].copy()
        self._rot = np.zeros((nb, 3, 3))
        # per body, out of the kernel: summed node stiffness; position and rotation of the
        # last updating step (for replace_body)
        self._bout = np.full((nb, 13), np.nan)
        self._bout[:, 0] = 0.0
        self._last_ids = self._ids
        self._force = np.zeros((nb, 3))
        self._torque = np.zeros((nb, 3))
        self._wall_force = np.zeros((nw, 3))
        self._ipar = np.zeros(5, dtype=np.int64)
        self._info = np.zeros(6, dtype=np.int64)
        skin = self.params.skin
        if skin is None:
            skin = 0.1 * float(self._radius.min()) if nb else 1.0
        self._skin = min(skin, self._skin) if keep_skin else skin
        p = self.params
        # kn, ks, mu, mu_wall, dt (per call), half skin; out: max overlap, elastic energy,
        # slip work, critical step (_contact_kernel.F_*)
        self._fpar = np.zeros(N_FPAR + nw)  # then each wall's contact stiffness, out
        self._fpar[:6] = (p.kn, p.ks, p.mu, p.wall_friction, 0.0, 0.5 * self._skin)
        self._fpar[F_DT_CRIT] = math.inf

    def _reset_pairs(self):
        """An empty pair list (its buffers)."""
        self._pairs = np.zeros((0, 5), dtype=np.int64)
        self._keys = np.zeros(0, dtype=np.int64)
        self._recheck_cl = np.zeros(0)
        self._sizes = np.zeros(0, dtype=np.int64)
        self._histbuf = np.zeros((0, 6))
        self._stamp = np.zeros(0, dtype=np.int64)
        self._travel = np.zeros(0)
        self._recheck = np.zeros(0)
        self._pout = np.zeros((0, POUT))
        self._rec_int = np.zeros((0, 3), dtype=np.int64)
        self._rec_flt = np.zeros((0, 10))

    def _save_history(self, involving=None):
        """Move the live history slabs back into the per-pair dict (before a rebuild).

        ``involving`` (a body id): only that body's pairs (a replacement that updates the
        list incrementally: the other pairs' springs stay live in their slabs).
        """
        if self._dirty or not self._pairs_valid or self._pairs.shape[0] == 0:
            return
        # Strategy: which slabs hold a spring of this step, in one compiled pass; only those
        # are copied out, pair by pair
        keys = self._keys
        if involving is not None:
            a_id = (keys >> 31) & 0x7FFFFFFF
            b_id = keys & 0x7FFFFFFF
            rows = np.flatnonzero((a_id == involving) | ((self._pairs[:, 2] == 0) & (b_id == involving)))
            live = np.zeros(keys.size, dtype=bool)
            live[rows] = _live_slabs(self._stamp, self._pairs[rows, 3], self._sizes[rows], self._step)
            self._hist = {k: v for k, v in self._hist.items() if involving not in (k[1], k[2])}
        else:
            live = _live_slabs(self._stamp, self._pairs[:, 3], self._sizes, self._step)
            in_list = set(keys.tolist())
            # saved histories of listed pairs that are no longer in contact go
            self._hist = {k: v for k, v in self._hist.items() if _pair_key(*k) not in in_list}
        geoms = self._geoms
        for p in np.flatnonzero(live).tolist():
            key = _key_tuple(int(keys[p]))
            if key[1] not in geoms or (key[0] == 0 and key[2] not in geoms):
                continue  # a body removed since the list was made (two breakages at one check)
            off = int(self._pairs[p, 3])
            size = int(self._sizes[p])
            self._hist[key] = (self._histbuf[off : off + size].copy(), self._stamp[off : off + size].copy())

    def _rebuild(self, pos, quat, wall_pos):
        """New candidate-pair list (bounding spheres + margin + skin); histories carried over.

        The live slabs must have been saved (:meth:`_save_history`) before the old list
        was invalidated.
        """
        ids = self._ids
        nb = ids.size
        reach = self.params.margin + self._skin
        rad = self._radius
        ia = ib = np.zeros(0, dtype=np.int64)
        if nb > 1:
            if nb <= 64:
                ia, ib = np.triu_indices(nb, 1)
            else:
                cand = cKDTree(pos).query_pairs(2.0 * float(rad.max()) + reach, output_type="ndarray")
                ia, ib = (cand[:, 0], cand[:, 1]) if cand.size else (ia, ib)
            d = np.linalg.norm(pos[ia] - pos[ib], axis=1)
            keep = d <= rad[ia] + rad[ib] + reach
            ia, ib = ia[keep], ib[keep]
            # order each pair by id, so a pair's key and slab layout do not depend on rows
            swap = ids[ia] > ids[ib]
            ia, ib = np.where(swap, ib, ia), np.where(swap, ia, ib)
        nw = self._wall_ids.size
        ba = wa = np.zeros(0, dtype=np.int64)
        if nw and nb:
            height = np.einsum("bwk,wk->bw", pos[:, None, :] - wall_pos[None, :, :], self._wall_normal)
            ba, wa = np.nonzero(height <= rad[:, None] + reach)
        # Strategy: the whole table at once: rows (a, b, kind, slab offset), slab sizes, keys
        a = np.concatenate([ia, ba]).astype(np.int64)
        b = np.concatenate([ib, wa]).astype(np.int64)
        kind = np.concatenate([np.zeros(ia.size, np.int64), np.ones(ba.size, np.int64)])
        nodes_of = self._bint[:, 1] - self._bint[:, 0]
        sizes = nodes_of[a] + np.where(kind == 0, nodes_of[np.minimum(b, max(nb - 1, 0))] if nb else 0, 0)
        offs = np.concatenate([[0], np.cumsum(sizes)[:-1]]) if sizes.size else np.zeros(0, np.int64)
        off = int(sizes.sum())
        # cluster slabs (temporal culling of whole clusters; body pairs only)
        clusters_of = self._bint[:, 3] - self._bint[:, 2]
        csizes = np.where(kind == 0, clusters_of[a] + clusters_of[np.minimum(b, max(nb - 1, 0))] if nb else 0, 0)
        coffs = np.concatenate([[0], np.cumsum(csizes)[:-1]]) if csizes.size else np.zeros(0, np.int64)
        table = np.column_stack([a, b, kind, offs, coffs]).astype(np.int64).reshape(-1, 5)
        other = np.where(kind == 0, ids[np.minimum(b, max(nb - 1, 0))] if nb else 0,
                         self._wall_ids[np.minimum(b, max(nw - 1, 0))] if nw else 0)
        keys = _pair_keys(kind, ids[a] if nb else a, other)
        # the slab buffers with room for the pairs of later fragments (:meth:`_append`)
        caps = self.__dict__.setdefault("_caps", {})
        room = int(1.5 * off) + 1024
        caps["_histbuf"] = np.zeros((room, 6))  # (lazily zeroed pages)
        caps["_stamp"] = np.empty(room, dtype=np.int64)
        caps["_recheck"] = np.empty(room)
        hist = caps["_histbuf"][:off]
        stamp = caps["_stamp"][:off]
        stamp[:] = _NO_STAMP
        caps["_recheck"][:off] = -1.0
        if self._hist:
            row_of = dict(zip(keys.tolist(), range(keys.size)))
            for key, (h, st) in self._hist.items():
                p = row_of.get(_pair_key(*key))
                if p is not None and h.shape[0] == sizes[p]:
                    o = int(offs[p])
                    hist[o : o + h.shape[0]] = h
                    stamp[o : o + h.shape[0]] = st
        self._hist = {}  # histories of pairs that left the list were not in contact
        self._pairs = np.ascontiguousarray(table)
        self._keys = keys
        self._sizes = sizes.astype(np.int64)
        self._histbuf = hist
        self._stamp = stamp
        # temporal culling state: every node is queried on the first step of a new list
        self._travel = np.zeros(table.shape[0])
        self._recheck = caps["_recheck"][:off]
        ncl = int(csizes.sum())
        caps["_recheck_cl"] = np.empty(int(1.5 * ncl) + 256)
        self._recheck_cl = caps["_recheck_cl"][:ncl]
        self._recheck_cl[:] = -1.0
        self._pout = np.zeros((table.shape[0], POUT))  # the kernel's per-pair outputs
        self._ensure_records(off)
        self._ref_pos = pos.copy()
        self._ref_quat = quat.copy()
        self._ref_wall = wall_pos.copy()
        self._pairs_valid = True
        self.n_rebuilds += 1

    def _apply_pending(self, pos, quat, wall_pos):
        """Bring the pair list up to date after bodies were replaced or removed, without rebuilding it.

        Strategy (incremental updates, DESIGN.md §8): the pairs of the bodies that stay
        keep their rows, slabs, histories and culling state (their slots are renumbered);
        the removed bodies' rows go (their slabs are left as holes until the next full
        rebuild); the new bodies' pairs are searched around them only, with twice the skin
        (the other bodies' Verlet references are older: they may move by up to a skin from
        the new ones' before a rebuild), and appended with the histories the new bodies
        inherited. ``pos``, ``quat`` (rows in :attr:`ids` order) and ``wall_pos`` are the
        state of this step.
        """
        old_ids = self._pending
        self._pending = None
        new_ids = self._ids
        nb = new_ids.size
        if nb == 0 or self._pairs.shape[0] == 0 and old_ids.size == 0:
            self._repack()
            return
        # old slot -> new slot (-1: removed)
        where = {int(i): k for k, i in enumerate(new_ids.tolist())}
        remap = np.array([where.get(int(i), -1) for i in old_ids.tolist()], dtype=np.int64)
        if old_ids.size == 0:
            remap = np.zeros(0, dtype=np.int64)
        table = self._pairs
        body = table[:, 2] == 0
        a_new = remap[table[:, 0]]
        b_new = np.where(body, remap[np.minimum(table[:, 1], max(old_ids.size - 1, 0))], table[:, 1])
        keep = (a_new >= 0) & (~body | (b_new >= 0))
        kept = np.column_stack([a_new, b_new, table[:, 2], table[:, 3], table[:, 4]])[keep]
        keys, sizes = self._keys[keep], self._sizes[keep]
        travel = self._travel[keep]
        ref_pos = np.zeros((nb, 3))
        ref_quat = np.zeros((nb, 4))
        alive = remap >= 0
        ref_pos[remap[alive]] = self._ref_pos[alive]
        ref_quat[remap[alive]] = self._ref_quat[alive]
        fresh = np.setdiff1d(np.arange(nb), remap[alive])
        ref_pos[fresh] = pos[fresh]
        ref_quat[fresh] = quat[fresh]
        old_skin = self._skin
        old_bout, old_last = self._bout, self._last_ids
        self._pack_bodies(keep_skin=True)
        # the kept bodies' poses of the last step (replace_body reads them) until the next step writes them
        row_of = {int(i): k for k, i in enumerate(old_last.tolist())}
        src = np.array([row_of.get(int(i), -1) for i in new_ids.tolist()], dtype=np.int64)
        have = (src >= 0) & (src < old_bout.shape[0])
        self._bout[have] = old_bout[src[have]]
        self._last_ids = new_ids
        reach = self.params.margin + old_skin + self._skin
        rad = self._radius
        ids = new_ids
        rows = []
        if fresh.size:
            # the new bodies' neighbours among all bodies (and among themselves, once)
            cand = cKDTree(pos).query_ball_point(pos[fresh], 2.0 * float(rad.max()) + reach)
            is_fresh = np.zeros(nb, dtype=bool)
            is_fresh[fresh] = True
            for f, near in zip(fresh.tolist(), cand):
                near = np.asarray(near, dtype=np.int64)
                near = near[(near != f) & (~is_fresh[near] | (near > f))]
                d = np.linalg.norm(pos[near] - pos[f], axis=1)
                near = near[d <= rad[near] + rad[f] + reach]
                lo = np.where(ids[near] < ids[f], near, f)
                hi = np.where(ids[near] < ids[f], f, near)
                rows.append(np.column_stack([lo, hi, np.zeros_like(lo)]))
            nw = self._wall_ids.size
            if nw:
                height = np.einsum("bwk,wk->bw", pos[fresh][:, None, :] - wall_pos[None, :, :], self._wall_normal)
                fa, wa = np.nonzero(height <= rad[fresh][:, None] + reach)
                rows.append(np.column_stack([fresh[fa], wa, np.ones_like(wa)]))
        add = np.concatenate(rows).astype(np.int64).reshape(-1, 3) if rows else np.zeros((0, 3), np.int64)
        nodes_of = self._bint[:, 1] - self._bint[:, 0]
        akind = add[:, 2]
        asizes = nodes_of[add[:, 0]] + np.where(akind == 0, nodes_of[np.minimum(add[:, 1], nb - 1)], 0)
        total = self._histbuf.shape[0]
        aoffs = total + np.concatenate([[0], np.cumsum(asizes)[:-1]]) if asizes.size else np.zeros(0, np.int64)
        nw = self._wall_ids.size
        aother = np.where(akind == 0, ids[np.minimum(add[:, 1], nb - 1)],
                          self._wall_ids[np.minimum(add[:, 1], max(nw - 1, 0))] if nw else 0)
        akeys = _pair_keys(akind, ids[add[:, 0]], aother)
        extra = int(asizes.sum())
        hist = np.zeros((extra, 6))
        stamp = np.full(extra, _NO_STAMP, dtype=np.int64)
        if self._hist and akeys.size:
            row_of = dict(zip(akeys.tolist(), range(akeys.size)))
            for key, (h, st) in self._hist.items():
                p = row_of.get(_pair_key(*key))
                if p is not None and h.shape[0] == asizes[p]:
                    o = int(aoffs[p]) - total
                    hist[o : o + h.shape[0]] = h
                    stamp[o : o + h.shape[0]] = st
        self._hist = {}  # the kept pairs' springs are live in their slabs; the new ones' are in place
        clusters_of = self._bint[:, 3] - self._bint[:, 2]
        acs = np.where(akind == 0, clusters_of[add[:, 0]] + clusters_of[np.minimum(add[:, 1], nb - 1)], 0)
        ctotal = self._recheck_cl.shape[0]
        acoffs = ctotal + np.concatenate([[0], np.cumsum(acs)[:-1]]) if acs.size else np.zeros(0, np.int64)
        self._append("_recheck_cl", np.full(int(acs.sum()), -1.0))
        self._pairs = np.ascontiguousarray(np.vstack([kept, np.column_stack([add, aoffs, acoffs])]).astype(np.int64))
        self._keys = np.concatenate([keys, akeys])
        self._sizes = np.concatenate([sizes, asizes]).astype(np.int64)
        self._append("_histbuf", hist)
        self._append("_stamp", stamp)
        self._append("_recheck", np.full(extra, -1.0))
        self._travel = np.concatenate([travel, np.zeros(add.shape[0])])
        self._pout = np.zeros((self._pairs.shape[0], POUT))
        self._ensure_records(self._histbuf.shape[0])
        # the new pairs' record rows (their slabs' offsets) touched now: the first step
        # with details would otherwise fault their fresh pages in (5-6 ms at 125 grains)
        self._rec_int[total:total + extra] = 0
        self._rec_flt[total:total + extra] = 0.0
        self._ref_pos = ref_pos
        self._ref_quat = ref_quat
        self.n_updates += 1

    def _ensure_records(self, n):
        """Room for ``n`` node records (one per slab row: the kernel writes a pair's at its slab offset).

        Strategy: the record buffers are scratch, written before they are read, so they are
        made uninitialised (a zeroed buffer of a thousand grains' slabs is tens of MB, whose
        clearing cost milliseconds), with a quarter to spare so that the few slabs a
        breakage appends seldom reallocate them.
        """
        if self._rec_int.shape[0] < n:
            room = n + n // 4 + 1024
            self._rec_int = np.empty((room, 3), dtype=np.int64)
            self._rec_flt = np.empty((room, 10))

    def update_pairs(self, pos, quat, wall_pos=None):
        """Bring the pair list up to date now after :meth:`replace_body`/:meth:`remove_body`, not at the next step.

        The incremental update the next :meth:`compute` would make (the changed bodies'
        pairs searched around them, the others' rows kept) is made here from the state
        given (rows in :attr:`ids` order, walls in :attr:`wall_ids` order), which must be
        the state of that next step — a host calls this at a breakage, between two steps,
        so that the step after it costs a normal step (plus the fragments' first full
        queries). The bodies' last poses are kept, so a further :meth:`replace_body`
        before the next step inherits histories as if none had been applied. Without a
        pending incremental change (a full rebuild is due, or nothing changed) it does
        nothing. Returns True if the list was updated.
        """
        if self._pending is None or self._dirty or not self._pairs_valid:
            return False
        nb, nw = self._ids.size, self._wall_ids.size
        pos = _as_rows(pos, (nb, 3), "pos")
        quat = _as_rows(quat, (nb, 4), "quat")
        wall_pos = self._F64_0x3 if wall_pos is None and nw == 0 else _as_rows(wall_pos, (nw, 3), "wall_pos")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat)) and np.all(np.isfinite(wall_pos))):
            return False  # left to the next step, which reports the bad state
        self._apply_pending(pos, quat, wall_pos)
        return True

    def _append(self, name, rows):
        """Append ``rows`` to the slab array ``name`` (a view of a buffer with room to spare).

        Strategy: the buffer doubles when full, so appending a few new pairs' slabs
        copies nothing most of the time (the slabs of a thousand grains' pairs are tens of MB).
        """
        caps = self.__dict__.setdefault("_caps", {})
        arr = getattr(self, name)
        n, k = arr.shape[0], rows.shape[0]
        cap = caps.get(name)
        if cap is None or arr.base is not cap or cap.shape[0] < n + k:
            cap = np.empty((max(n + k, 2 * n + 1024),) + arr.shape[1:], dtype=arr.dtype)
            cap[:n] = arr
            caps[name] = cap
        cap[n:n + k] = rows
        setattr(self, name, cap[:n + k])

    # ------------------------------------------------------------------ per step
    def _rows(self, ids):
        """Slot of each row of ``ids`` (None when ``ids`` is the model's own order)."""
        if ids is self._ids:
            return None
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if ids.shape == self._ids.shape and np.array_equal(ids, self._ids):
            return None
        if ids.size != self._ids.size or np.unique(ids).size != ids.size:
            raise ValueError(f"ids must list each of the {self._ids.size} registered bodies once, got {ids.size} ids")
        order = np.argsort(self._ids)
        where = np.searchsorted(self._ids, ids, sorter=order)
        where = np.minimum(where, self._ids.size - 1)
        slots = order[where]
        bad = self._ids[slots] != ids
        if np.any(bad):
            raise ValueError(f"unknown body id {int(ids[np.argmax(bad)])}")
        return slots

    def _run_kernel(self, pos, quat, vel, angvel, wall_pos, wall_vel, dt, update, want_rec, launch=None):
        """The contact step on the packed arrays (the kernel's buffers hold the results).

        ``launch(kernel, args)``, if given, makes the first kernel call instead of a plain
        ``kernel(*args)`` (the YADE host runs it on another thread while it writes to
        YADE); it must return once the call is done and raise what the call raised.
        """
        if self._dirty:
            self._repack()
        elif self._pending is not None:
            self._apply_pending(pos, quat, wall_pos)
        fpar = self._fpar
        fpar[4] = dt
        ipar = self._ipar
        ipar[0] = self._step + 1 if update else self._step
        ipar[1] = update
        ipar[2] = want_rec
        ipar[4] = self.temporal_culling
        for attempt in range(2):
            if not self._pairs_valid:
                # state is checked by the kernel first; rebuild only from finite state
                if np.all(np.isfinite(pos)) and np.all(np.isfinite(wall_pos)):
                    self._rebuild(pos, quat, wall_pos)
                else:
                    self._pairs_valid = False
            ipar[3] = self._pairs_valid
            # both kernels give identical results; threads only pay off with many pairs
            kernel = (_contact_kernel_parallel if self._pairs.shape[0] >= self.parallel_pairs
                      and numba.get_num_threads() > 1 else _contact_kernel)
            args = (self._bint, self._bflt, self._axes, self._nodes, self._cl, self._cl_node,
                    self._pool, self._wall_normal, self._pairs, self._histbuf, self._stamp, pos, quat, vel,
                    angvel, wall_pos, wall_vel, self._ref_pos if self._pairs_valid else pos,
                    self._ref_quat if self._pairs_valid else quat,
                    self._ref_wall if self._pairs_valid else wall_pos, fpar, ipar,
                    self._rot, self._force, self._torque, self._wall_force, self._bout,
                    self._rec_int, self._rec_flt, self._info, self._travel, self._recheck, self._pout,
                    self._recheck_cl)
            if launch is not None and attempt == 0:
                launch(kernel, args)
            else:
                kernel(*args)
            status = self._info[0]
            if status == _REBUILD:
                self._save_history()
                self._pairs_valid = False
                continue
            break
        if status == _BAD_BODY:
            s = int(self._info[1])
            raise ValueError(
                f"body {int(self._ids[s])}: non-finite or zero state (pos {pos[s].tolist()}, quat {quat[s].tolist()}, "
                f"vel {vel[s].tolist()}, angvel {angvel[s].tolist()})"
            )
        if status == _BAD_WALL:
            w = int(self._info[1])
            raise ValueError(f"wall {int(self._wall_ids[w])}: non-finite position {wall_pos[w].tolist()} or velocity {wall_vel[w].tolist()}")
        if not self._pairs_valid:
            raise ValueError("non-finite positions")  # pragma: no cover (caught by the kernel)
        if update:
            self._step += 1
            self._last_ids = self._ids
            self._frag_pose = {}

    def compute(self, ids, pos, quat, vel, angvel, wall_pos, wall_vel, dt, *, want_details=False):
        """Contact forces of one step (one numba call in the common case).

        Parameters
        ----------
        ids : (B,) int
            Body ids of the rows; fastest when it is :attr:`ids` itself.
        pos : (B, 3) float
            Centroid positions, world, m.
        quat : (B, 4) float
            Orientations (w, x, y, z), body → world, unit.
        vel : (B, 3) float
            Centroid velocities, m/s (YADE: the mid-step velocity).
        angvel : (B, 3) float
            Angular velocities, world frame, rad/s.
        wall_pos : (W, 3) float or None
            A point of each wall's plane, rows in :attr:`wall_ids` order, m.
        wall_vel : (W, 3) float or None
            Wall velocities, m/s.
        dt : float
            Time step, s (for the incremental tangential spring).
        want_details : bool, keyword-only
            Also keep the node records behind :meth:`ContactResult.node_forces` and
            :meth:`ContactResult.patches` (costs a copy; breakage checks ask for it).

        Returns
        -------
        ContactResult

        Raises
        ------
        ValueError
            Wrong shapes, unknown ids, non-finite state (naming the body), dt <= 0.
        """
        if not dt > 0.0 or not math.isfinite(dt):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        nb = self._ids.size
        nw = self._wall_ids.size
        slots = self._rows(ids)
        pos = _as_rows(pos, (nb, 3), "pos")
        quat = _as_rows(quat, (nb, 4), "quat")
        vel = _as_rows(vel, (nb, 3), "vel")
        angvel = _as_rows(angvel, (nb, 3), "angvel")
        if nw == 0 and wall_pos is None:
            wall_pos = wall_vel = self._F64_0x3
        else:
            wall_pos = _as_rows(wall_pos, (nw, 3), "wall_pos")
            wall_vel = _as_rows(wall_vel, (nw, 3), "wall_vel") if wall_vel is not None else np.zeros((nw, 3))
        if slots is not None:
            inv = np.empty_like(slots)
            inv[slots] = np.arange(slots.size)
            pos, quat, vel, angvel = pos[inv], quat[inv], vel[inv], angvel[inv]
        self._run_kernel(pos, quat, vel, angvel, wall_pos, wall_vel, float(dt), True, bool(want_details))
        force = self._force.copy()
        torque = self._torque.copy()
        if slots is not None:
            force = force[slots]
            torque = torque[slots]
        info = self._info.tolist()
        records = None
        if want_details:
            k = info[4]
            records = (self._rec_int[:k].copy(), self._rec_flt[:k].copy(), self._ids, self._wall_ids)
        return ContactResult(
            np.asarray(ids, dtype=np.int64) if slots is not None else self._ids,
            force,
            torque,
            self._wall_ids,
            self._wall_force.copy(),
            info[2],
            info[3],
            self._pairs.shape[0],
            self._fpar.item(F_MAX_OVERLAP),
            bool(want_details),
            records,
            elastic_energy=self._fpar.item(F_ELASTIC),
            friction_dissipation=self._fpar.item(F_DISSIPATION),
            dt_critical=self._fpar.item(F_DT_CRIT),
        )

    def compute_forces(self, pos, quat, vel, angvel, wall_pos, wall_vel, dt):
        """Per-step fast path of :meth:`compute`: no reordering, no result object.

        Rows must follow :attr:`ids` (walls :attr:`wall_ids`) and the arrays must be
        float64, C-contiguous, of the shapes of :meth:`compute` (``wall_pos``/``wall_vel``
        may be None without walls). Non-finite states raise ``ValueError`` as in
        :meth:`compute`; the tangential histories advance the same way.

        Returns
        -------
        force, torque : (B, 3) float
        wall_force : (W, 3) float
            The model's own buffers, valid until the next call (copy them to keep them).
            :meth:`last_result` wraps them in a :class:`ContactResult` when needed.
        """
        nb = self._ids.size
        nw = self._wall_ids.size
        if wall_pos is None and nw == 0:
            wall_pos = wall_vel = self._F64_0x3
        for name, a, shape in (("pos", pos, (nb, 3)), ("quat", quat, (nb, 4)), ("vel", vel, (nb, 3)),
                               ("angvel", angvel, (nb, 3)), ("wall_pos", wall_pos, (nw, 3)),
                               ("wall_vel", wall_vel, (nw, 3))):
            if type(a) is not np.ndarray or a.shape != shape or a.dtype is not _F64 or not a.flags.c_contiguous:
                raise ValueError(f"{name} must be a C-contiguous float64 array of shape {shape}, got "
                                 f"{type(a).__name__} {getattr(a, 'shape', '')} {getattr(a, 'dtype', '')}")
        if not dt > 0.0 or not math.isfinite(dt):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        self._run_kernel(pos, quat, vel, angvel, wall_pos, wall_vel, float(dt), True, False)
        return self._force, self._torque, self._wall_force

    def wall_stiffness(self):
        """(W,) float: each wall's contact stiffness at the last step, N/m (rows follow :attr:`wall_ids`).

        The sum of ``max(kn, ks)`` of the node springs on the wall, as the per-body sums of
        the time-step rule; a servo-controlled wall needs it
        (:mod:`idem_yade.mechanics.servo`). Zero before the first step.
        """
        if self._dirty:
            return np.zeros(self._wall_ids.size)
        return self._fpar[N_FPAR:N_FPAR + self._wall_ids.size].copy()

    def last_result(self):
        """:class:`ContactResult` (without details) of the last :meth:`compute` or :meth:`compute_forces`.

        Rows follow :attr:`ids`; call it before the next step.
        """
        info = self._info.tolist()
        f = self._fpar
        return ContactResult(self._ids, self._force.copy(), self._torque.copy(), self._wall_ids,
                             self._wall_force.copy(), info[2], info[3], self._pairs.shape[0], f.item(F_MAX_OVERLAP),
                             elastic_energy=f.item(F_ELASTIC), friction_dissipation=f.item(F_DISSIPATION),
                             dt_critical=f.item(F_DT_CRIT))

    def overlaps(self, ids, pos, quat, wall_pos=None, *, tolerance=0.0):
        """Overlaps deeper than ``tolerance`` (m), without touching the histories.

        Returns a list of :class:`Overlap` (one per overlapping pair, with its deepest
        node overlap and its number of penetrating nodes), deepest first. Used to
        report initial overlaps before a run.
        """
        nb = self._ids.size
        nw = self._wall_ids.size
        slots = self._rows(ids)
        pos = _as_rows(pos, (nb, 3), "pos")
        quat = _as_rows(quat, (nb, 4), "quat")
        if nw == 0 and wall_pos is None:
            wall_pos = self._F64_0x3
        else:
            wall_pos = _as_rows(wall_pos, (nw, 3), "wall_pos")
        if slots is not None:
            inv = np.empty_like(slots)
            inv[slots] = np.arange(slots.size)
            pos, quat = pos[inv], quat[inv]
        zeros = np.zeros((nb, 3))
        self._run_kernel(pos, quat, zeros, zeros, wall_pos, np.zeros_like(wall_pos), 1.0, False, True)
        k = int(self._info[4])
        rec_int = self._rec_int[:k]
        depth = self._rec_flt[:k, 9]
        found = {}
        for (owner, other, kind), d in zip(rec_int.tolist(), depth.tolist()):
            if kind == 0:
                a, b = sorted((int(self._ids[owner]), int(self._ids[other])))
            else:
                a, b = int(self._ids[owner]), int(self._wall_ids[other])
            key = (a, b, kind == 1)
            dmax, n = found.get(key, (0.0, 0))
            found[key] = (max(dmax, d), n + 1)
        out = [Overlap(a, b, w, d, n) for (a, b, w), (d, n) in found.items() if d > tolerance]
        out.sort(key=lambda o: -o.depth)
        return out

    @property
    def dt_critical(self):
        """Critical time step of the bodies in contact at the last step, s (``inf`` without contact).

        ``min_b sqrt(m_b* / k_b)``: ``k_b`` the summed stiffness ``Σ max(k_n, k_s)`` of the
        node springs acting on body ``b`` at that step, ``m_b*`` its
        :func:`effective_mass`.
        """
        return float(self._fpar[F_DT_CRIT]) if not self._dirty else math.inf

    def body_stiffness(self):
        """(B,) summed node stiffness ``k_b`` of each body at the last step, N/m (rows in :attr:`ids` order)."""
        if self._dirty:
            return np.zeros(self._ids.size)
        return self._bout[:, 0].copy()

    def node_weights(self, id):
        """(N,) stiffness weight of each node of body ``id`` (order of ``particle.nodes``).

        ``a_p / reference_area`` with ``stiffness="per_area"``, 1 with ``"per_node"``;
        a node's stiffness against a wall is ``kn`` times its weight, half of that in a
        grain–grain pair.
        """
        g = self._geoms[int(id)]
        w = np.empty(g.area.size)
        if self.params.stiffness == "per_area":
            w[g.perm] = g.area / self.params.reference_area
        else:
            w[:] = 1.0
        return w

    def critical_timestep(self):
        """Bound on the critical step of the registered bodies, s: every node of each body in contact.

        ``min_b sqrt(m_b* / (max(kn, ks) Σ_p w_p))`` over the bodies, ``w_p`` their node
        weights (:meth:`node_weights`): no overlap of a body with walls can engage more
        stiffness than all its nodes. A fixed time step is checked against it before a
        run (:mod:`idem_yade.mechanics.timestep`); ``inf`` without bodies.
        """
        k = max(self.params.kn, self.params.ks)
        per_area = self.params.stiffness == "per_area"
        cache = self.__dict__.setdefault("_dt_of", {})  # particle id -> (particle, its bound)
        dt = math.inf
        for g in self._geoms.values():
            hit = cache.get(id(g.particle))
            if hit is None or hit[0] is not g.particle:
                w = float(g.area.sum()) / self.params.reference_area if per_area else float(g.area.size)
                hit = cache[id(g.particle)] = (g.particle, math.sqrt(g.m_eff / (k * w)))
            dt = min(dt, hit[1])
        if len(cache) > 2 * len(self._geoms) + 64:  # forget the particles of removed bodies
            live = {id(g.particle) for g in self._geoms.values()}
            self.__dict__["_dt_of"] = {i: v for i, v in cache.items() if i in live}
        return dt

    # ------------------------------------------------------------------ breakage
    def replace_body(self, parent_id, fragments):
        """Replace body ``parent_id`` by its fragments, carrying the tangential histories over.

        Parameters
        ----------
        parent_id : int
            A registered body.
        fragments : sequence of (int, ImageParticle)
            New ids and particles. Each particle must share the parent's grid frame (as
            :func:`idem_yade.breakage.fragment.make_fragments` makes them: same voxel
            size, ``origin`` in the parent's grid) and be placed in the world by the
            parent's pose.

        Notes
        -----
        A fragment keeps the parent's surface nodes that lie on its surface
        (:meth:`ImageParticle.from_mask <idem_yade.particles.particle.ImageParticle.from_mask>`
        with ``parent``); those nodes are recognised by their position in the shared grid
        frame, and keep their spring histories against walls and other grains. The
        histories of a neighbour's nodes that touched the parent go to the fragment in
        whose field the node lies deepest (at the positions of the last step). Histories
        of the new nodes (fracture faces) start from zero.
        """
        parent_id = int(parent_id)
        if parent_id not in self._geoms:
            raise KeyError(f"no body with id {parent_id}")
        frags = [(int(i), p) for i, p in fragments]
        for i, p in frags:
            if i in self._geoms or i in self._walls:
                raise ValueError(f"id {i} is already registered")
            if not isinstance(p, ImageParticle):
                raise TypeError(f"fragment {i}: particle must be an ImageParticle, got {type(p).__name__}")
        parent = self._geoms[parent_id]
        geoms = {i: self._geometry(p) for i, p in frags}
        # incremental (the live list stays): only the parent's springs are needed here
        inc = self.incremental_updates and not self._dirty and self._pairs_valid
        self._save_history(involving=parent_id if inc else None)
        new_hist = _inherit_histories(parent_id, parent, geoms, self._hist, self._geoms, self._walls,
                                      self._pose, self._step)
        pose = self._pose(parent_id)
        self._hist = {k: v for k, v in self._hist.items() if parent_id not in (k[1], k[2])}
        self._hist.update(new_hist)
        del self._geoms[parent_id]
        self._frag_pose.pop(parent_id, None)
        for i, g in geoms.items():
            self._geoms[i] = g
            if pose is not None:
                self._frag_pose[i] = _fragment_pose(pose, parent.particle, g.particle)
        self._forget_areas()
        self._structure_changed(incremental=True)

    def _pose(self, id):
        """``(pos (3,), rot (3, 3))`` of body ``id`` at the last updating step, or None."""
        if id in self._frag_pose:
            return self._frag_pose[id]
        if not hasattr(self, "_bout"):
            return None
        hit = np.flatnonzero(self._last_ids == id)
        if hit.size == 0:
            return None
        s = int(hit[0])
        if s >= self._bout.shape[0] or not np.all(np.isfinite(self._bout[s])):
            return None
        return self._bout[s, 1:4].copy(), self._bout[s, 4:13].reshape(3, 3).copy()


def _fragment_pose(pose, parent, frag):
    """World pose of a fragment that sits where it was in its parent (shared grid frame)."""
    pos, rot = pose
    r = rot @ parent.axes.T
    return pos + r @ (frag.centroid - parent.centroid), r @ frag.axes


def _slab_layout(key, geoms):
    """``{body id: (offset, size)}`` of the halves of a pair's history slab (see ``_rebuild``)."""
    kind, a, b = key
    if kind == 1:
        return {a: (0, geoms[a].nodes.shape[0])}
    nb = geoms[b].nodes.shape[0]
    return {b: (0, nb), a: (nb, geoms[a].nodes.shape[0])}


def _inherit_histories(parent_id, parent, frags, hist, geoms, walls, pose_of, step):
    """Histories of the pairs of ``parent_id`` handed to its fragments (see ``ContactModel.replace_body``).

    Returns ``{new key: (hist (n, 6), stamp (n,))}``; only springs live at ``step`` move.
    """
    from ..particles.field import trilinear

    h = parent.particle.voxel_size
    p_grid = parent.particle.body_to_grid(parent.nodes)
    tree = cKDTree(p_grid)
    # parent slot of each fragment node (slab order), -1 for new nodes
    match = {}
    for i, g in frags.items():
        if g.particle.voxel_size != h:
            raise ValueError(f"fragment {i}: voxel size {g.particle.voxel_size!r} differs from the parent's {h!r}")
        dist, idx = tree.query(g.particle.body_to_grid(g.nodes), distance_upper_bound=1e-6 * h)
        match[i] = np.where(np.isfinite(dist), idx, -1)
    all_geoms = dict(geoms)
    all_geoms.update(frags)
    out = {}
    p_pose = pose_of(parent_id)

    def slab(key):
        if key not in out:
            n = sum(size for _, size in _slab_layout(key, all_geoms).values())
            out[key] = (np.zeros((n, 6)), np.full(n, _NO_STAMP, dtype=np.int64))
        return out[key]

    def pair_key(kind, body, other):
        if kind == 1:
            return (1, body, other)
        return (0, min(body, other), max(body, other))

    for key, (hbuf, stamp) in hist.items():
        kind, a, b = key
        if parent_id not in (a, b) or not np.any(stamp == step):
            continue
        other = b if a == parent_id else a
        lay = _slab_layout(key, geoms)
        # the parent's nodes: to the fragments that keep them
        off, size = lay[parent_id]
        ph, ps = hbuf[off:off + size], stamp[off:off + size]
        for i, m in match.items():
            keep = (m >= 0) & (ps[np.maximum(m, 0)] == step)
            if not np.any(keep):
                continue
            nk = pair_key(kind, i, other)
            fh, fs = slab(nk)
            o, _ = _slab_layout(nk, all_geoms)[i]
            dst = o + np.flatnonzero(keep)
            fh[dst] = ph[m[keep]]
            fs[dst] = step
        if kind == 1:
            continue
        # the other body's nodes that touched the parent: to the fragment they are deepest in
        off, size = lay[other]
        live = np.flatnonzero(stamp[off:off + size] == step)
        o_pose = pose_of(other)
        if live.size == 0 or p_pose is None or o_pose is None:
            continue
        world = o_pose[0] + geoms[other].nodes[live] @ o_pose[1].T
        grid = parent.particle.body_to_grid((world - p_pose[0]) @ p_pose[1])
        depth = np.stack([trilinear(g.particle.field, g.particle.field_origin, h, grid)[0] for g in frags.values()])
        best = np.argmax(depth, axis=0)
        for k, i in enumerate(frags):
            sel = live[best == k]
            if sel.size == 0:
                continue
            nk = pair_key(0, i, other)
            fh, fs = slab(nk)
            o, _ = _slab_layout(nk, all_geoms)[other]
            fh[o + sel] = hbuf[off + sel]
            fs[o + sel] = step
    return out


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
        w = node_areas(p).sum() / reference_area if stiffness == "per_area" else float(p.n_nodes)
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
