"""Fragments of a broken grain: sheet sides, set intersections, 26-connected labelling, tiny-piece merging, the minimum fragment and new particles (paper §2.2.2–2.2.3, Eq. 15, Fig. 6).

Contract: a split never removes or duplicates a voxel — every voxel of the parent gets
exactly one fragment label, so the fragments' voxel counts (and masses) add up to the
parent's exactly; the voxels that are fines (:class:`FinesPart`, cut into the chips that
become fine bodies, :mod:`idem_yade.breakage.fines`) are counted with them.

The minimum fragment (:func:`minimum_fragment`) is a physical size — a fraction of the
original grain's volume, or a volume-equivalent diameter in metres — with a voxel floor
below which a piece is not resolved; the larger of the two applies and the result says
which. A piece below it is not a grain: it joins a neighbour (Eq. 15's tiny pieces) or,
when a failing grain cannot be cut into two pieces above it, is fines. Labels live on the box of a :class:`~idem_yade.breakage.fracture.GrainVoxels`
(0 = background, 1..n = fragments). New particles share the parent's grid frame, and
are placed in the world by the parent's pose; what leaves this module is in SI units,
world frame for poses and velocities.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..particles import field as _field
from ..particles.particle import ImageParticle
from . import fines as _fn
from . import resample as _rs
from .stress import size_effect_strength

__all__ = [
    "CHIP_FRACTION",
    "UnresolvedPiece",
    "MINIMUM_LIMITS",
    "MinimumFragment",
    "minimum_fragment",
    "FinesPart",
    "fines_of_pieces",
    "merge_fines",
    "fragment_of_points",
    "separate_siblings",
    "keep_out",
    "Fragment",
    "sheet_codes",
    "label_pieces",
    "merge_small",
    "mechanism",
    "make_fragments",
]

log = logging.getLogger(__name__)

#: A piece lighter than this fraction of the parent makes a two-piece break a "chipping".
CHIP_FRACTION = 0.2

_STRUCT26 = np.ones((3, 3, 3), dtype=bool)


class UnresolvedPiece(ValueError):
    """A piece has no surface of its own at this voxel size (its bounded, smoothed field never
    reaches zero) and no other piece to join: it cannot be a grain (:func:`make_fragments`)."""


#: What may set the minimum fragment: the fraction of the original grain's volume, the
#: length given, or the voxel floor (the resolution).
MINIMUM_LIMITS = ("fraction", "size", "voxels")


@dataclass(frozen=True)
class MinimumFragment:
    """The smallest piece a breakage of one grain may leave (docs/design.md §5, minimum size).

    Attributes
    ----------
    volume : float
        The minimum used, m³: the larger of ``physical_volume`` and ``floor_volume``.
    physical_volume : float
        The physical minimum, m³ (a fraction of the original grain's volume, or the
        volume of a sphere of the given diameter).
    floor_volume : float
        The voxel floor, m³ (``floor_voxels`` voxels).
    voxels : int
        ``volume`` in voxels of the grain's image (rounded up): the size ``merge_small``
        and the comminution rule compare pieces with.
    limit : str
        Which one sets ``volume``: "fraction", "size" or "voxels" (the floor binds).
    """

    volume: float
    physical_volume: float
    floor_volume: float
    voxels: int
    limit: str

    @property
    def diameter(self):
        """Volume-equivalent diameter of ``volume``, m."""
        return (6.0 * self.volume / math.pi) ** (1.0 / 3.0)

    @property
    def floor_binds(self):
        """True when the voxel floor, not the physical size, sets the minimum."""
        return self.limit == "voxels"

    def describe(self):
        """One line for logs and event reasons."""
        text = f"{self.volume:.4g} m³ (d = {self.diameter * 1e6:.4g} µm, {self.voxels} voxels, set by {self.limit}"
        if self.floor_binds:
            text += f"; the physical minimum {self.physical_volume:.4g} m³ is below the voxel floor"
        return text + ")"


def minimum_fragment(voxel_size, *, original_volume, fraction, size=None, floor_voxels=64):
    """The minimum fragment of a grain imaged at ``voxel_size`` (see :class:`MinimumFragment`).

    Parameters
    ----------
    voxel_size : float
        Voxel edge of the grain's image, m.
    original_volume : float
        Volume of the original grain it descends from (itself for an original), m³.
    fraction : float
        Minimum as a fraction of ``original_volume``, in (0, 0.5); used when ``size``
        is None.
    size : float or None
        Minimum as a volume-equivalent diameter, m; overrides ``fraction``.
    floor_voxels : int
        The voxel floor: a piece of fewer voxels is not resolved, whatever its size.

    Returns
    -------
    MinimumFragment
    """
    h = float(voxel_size)
    if not (math.isfinite(h) and h > 0.0):
        raise ValueError(f"voxel_size must be a finite positive length in m, got {voxel_size!r}")
    v0 = float(original_volume)
    if not (math.isfinite(v0) and v0 > 0.0):
        raise ValueError(f"original_volume must be a finite positive volume in m³, got {original_volume!r}")
    if not (isinstance(floor_voxels, (int, np.integer)) and floor_voxels >= 1):
        raise ValueError(f"floor_voxels must be an int >= 1, got {floor_voxels!r}")
    if size is None:
        f = float(fraction)
        if not (math.isfinite(f) and 0.0 < f < 0.5):
            raise ValueError(f"fraction must be in (0, 0.5), got {fraction!r}")
        physical, limit = f * v0, "fraction"
    else:
        d = float(size)
        if not (math.isfinite(d) and d > 0.0):
            raise ValueError(f"size must be a finite positive length in m, got {size!r}")
        d0 = (6.0 * v0 / math.pi) ** (1.0 / 3.0)
        if d > d0 * (1.0 + 1e-12):
            raise ValueError(f"the minimum fragment size {d!r} m is above the original grain's size {d0:.4g} m "
                             "(volume-equivalent diameter)")
        physical, limit = math.pi / 6.0 * d**3, "size"
    floor = int(floor_voxels) * h**3
    if floor > physical:
        volume, limit = floor, "voxels"
    else:
        volume = physical
    # Strategy: round up, forgiving the last bits so that an exact multiple stays itself
    voxels = max(int(floor_voxels), int(math.ceil(volume / h**3 * (1.0 - 1e-12))))
    return MinimumFragment(volume=volume, physical_volume=physical, floor_volume=floor, voxels=voxels, limit=limit)


@dataclass(frozen=True)
class FinesPart:
    """Material of a broken grain below the minimum fragment: its fine bodies' chips, or what vanishes (``fines="vanish"``).

    Attributes
    ----------
    n_voxels : int
    volume : float
        m³.
    mass : float
        kg.
    momentum : (3,) float64
        World linear momentum it carries away, kg·m/s.
    kinetic_energy : float
        Kinetic energy of its rigid motion (translation of its centroid and rotation
        about it), J.
    centroid : (3,) float64
        World position of its centroid, m (the parent's centroid when empty).
    chips : tuple of :class:`~idem_yade.breakage.fines.Chip`
        Its 26-connected pieces, each with the place and radius of its fine body
        (``BreakageConfig(fines="bodies")``: they stay in the mechanics).
    """

    n_voxels: int
    volume: float
    mass: float
    momentum: np.ndarray
    kinetic_energy: float
    centroid: np.ndarray
    chips: tuple = ()

    @classmethod
    def empty(cls, pos):
        """No fines (at the world point ``pos``)."""
        z = np.zeros(3)
        z.flags.writeable = False
        c = np.array(pos, dtype=np.float64).reshape(3)
        c.flags.writeable = False
        return cls(0, 0.0, 0.0, z, 0.0, c)


def fines_of_pieces(parent, points_grid, *, pos, rot, vel, angvel, max_voxels=None):
    """The fines made of some voxels of ``parent``, moving with the parent's rigid motion.

    Parameters
    ----------
    parent : ImageParticle
    points_grid : (n, 3) float
        Centres of the voxels that become fines, parent's grid frame, m.
    pos : (3,) float
        Parent's world centroid, m.
    rot : (3, 3) float
        Parent's body → world rotation.
    vel, angvel : (3,) float
        Parent's world velocity (m/s) and angular velocity (rad/s).
    max_voxels : int or None
        The minimum fragment in voxels: larger chips are cut below it
        (:func:`~idem_yade.breakage.fines.chips_of_voxels`).

    Returns
    -------
    FinesPart
        Mass ``ρ n h³`` (as :class:`ImageParticle` counts it), momentum
        ``m (v + ω × (c − pos))``, kinetic energy ``½ m |v_c|² + ½ ωᵀ I_c ω`` with the
        voxels' inertia ``I_c`` about their centroid ``c`` (each voxel a cube).
    """
    pts = np.asarray(points_grid, dtype=np.float64).reshape(-1, 3)
    pos = np.asarray(pos, dtype=np.float64).reshape(3)
    if pts.shape[0] == 0:
        return FinesPart.empty(pos)
    rot = np.asarray(rot, dtype=np.float64).reshape(3, 3)
    vel = np.asarray(vel, dtype=np.float64).reshape(3)
    w = np.asarray(angvel, dtype=np.float64).reshape(3)
    h = parent.voxel_size
    n = pts.shape[0]
    volume = n * h**3
    mass = parent.density * volume
    world = pos + parent.grid_to_body(pts) @ rot.T
    c = world.mean(axis=0)
    r = world - c
    mv = parent.density * h**3
    inertia = mv * (np.sum(r * r) * np.eye(3) - r.T @ r) + n * mv * h * h / 6.0 * np.eye(3)
    vc = vel + np.cross(w, c - pos)
    momentum = mass * vc
    ke = 0.5 * mass * float(vc @ vc) + 0.5 * float(w @ inertia @ w)
    for a in (momentum, c):
        a.flags.writeable = False
    index = np.rint((pts - parent.field_origin) / h).astype(np.int64)
    chips = _fn.chips_of_voxels(parent, index, pos=pos, rot=rot, vel=vel, angvel=w, max_voxels=max_voxels)
    return FinesPart(n_voxels=int(n), volume=float(volume), mass=float(mass), momentum=momentum,
                     kinetic_energy=float(ke), centroid=c, chips=chips)


def merge_fines(parts, pos):
    """One :class:`FinesPart` of several (voxels, volume, mass, momentum and kinetic energy added;
    the centroid mass-weighted); ``FinesPart.empty(pos)`` when none has mass. None entries are skipped."""
    parts = [f for f in parts if f is not None and f.n_voxels > 0]
    if not parts:
        return FinesPart.empty(pos)
    if len(parts) == 1:
        return parts[0]
    mass = float(sum(f.mass for f in parts))
    momentum = np.sum([f.momentum for f in parts], axis=0)
    centroid = np.sum([f.mass * f.centroid for f in parts], axis=0) / mass
    for a in (momentum, centroid):
        a.flags.writeable = False
    return FinesPart(n_voxels=int(sum(f.n_voxels for f in parts)), volume=float(sum(f.volume for f in parts)),
                     mass=mass, momentum=momentum, kinetic_energy=float(sum(f.kinetic_energy for f in parts)),
                     centroid=centroid, chips=tuple(c for f in parts for c in f.chips))


def fragment_of_points(grain, fragments, points_grid, *, sheets=()):
    """Which fragment of ``grain`` each point lies on.

    Without ``sheets``: the fragment of the parent voxel nearest to the point. With the
    sheets that cut the parent: the fragment of the nearest parent voxel on the same
    side of every sheet as the point (its code, :func:`sheet_codes`), so that a point
    goes to the side the continuous sheet puts it on, not the side of the voxel faces
    (half a voxel off); a point whose code has no voxel within two voxels of it (a
    piece merged into a neighbour) takes its nearest voxel's fragment.

    Parameters
    ----------
    grain : GrainVoxels
        The parent's voxels (its box and grid frame, which the fragments share).
    fragments : sequence of Fragment
        The parent's fragments; voxels of the parent in none of them (fines) count as
        a piece of their own.
    points_grid : (n, 3) float
        Points in the parent's grid frame, m (contact points: on or near its surface).
    sheets : sequence of Sheet, keyword-only
        The sheets that made ``fragments`` (in the same grid frame), or none.

    Returns
    -------
    (n,) int64
        Index into ``fragments``, or −1 where that voxel left as fines.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points_grid, dtype=np.float64).reshape(-1, 3)
    h = grain.voxel_size
    labels = np.full(grain.mask.shape, -1, dtype=np.int64)  # -1: fines (a parent voxel in no fragment)
    for k, f in enumerate(fragments):
        idx = np.rint((f.particle.voxel_centres("grid") - grain.origin) / h).astype(np.int64)
        labels[tuple(idx.T)] = k
    voxel_label = labels[tuple(grain.index.T)]
    out = voxel_label[cKDTree(grain.points).query(pts)[1]]
    if len(sheets) and pts.shape[0]:
        vcode = sheet_codes(grain.points, sheets)
        pcode = sheet_codes(pts, sheets)
        for c in np.unique(pcode):
            on = np.flatnonzero(pcode == c)
            same = np.flatnonzero(vcode == c)
            if same.size == 0:
                continue
            d, j = cKDTree(grain.points[same]).query(pts[on])
            near = d <= 2.0 * h
            out[on[near]] = voxel_label[same[j[near]]]
    return out


@dataclass(frozen=True)
class Fragment:
    """One sub-grain of a breakage.

    Attributes
    ----------
    particle : ImageParticle
        Its shape and mass properties; its grid frame is the parent's.
    pos : (3,) float64
        World position of its centroid, m.
    rot : (3, 3) float64
        Body → world rotation (columns: its principal axes in the world).
    vel, angvel : (3,) float64
        World linear (m/s) and angular (rad/s) velocity, inherited from the parent's
        rigid motion.
    strength : float
        σ_B of the fragment by the Weibull size effect (Eq. 16), Pa.
    n_voxels : int
    mass : float
        kg.
    """

    particle: ImageParticle
    pos: np.ndarray
    rot: np.ndarray
    vel: np.ndarray
    angvel: np.ndarray
    strength: float
    n_voxels: int
    mass: float


def sheet_codes(points_grid, sheets):
    """Side code of each voxel from all sheets (the set intersections of Eq. 15).

    Parameters
    ----------
    points_grid : (n, 3) float
        Voxel centres, grid frame, m.
    sheets : sequence of Sheet
        At most 30.

    Returns
    -------
    (n,) int32
        ``Σ_k side_k · 2^k`` with ``side_k = 1`` where ``w ≥ h_k(u, v)``; voxels with one
        code lie in one cell of the arrangement of sheets.
    """
    pts = np.asarray(points_grid, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {pts.shape}")
    if len(sheets) > 30:
        raise ValueError(f"at most 30 sheets, got {len(sheets)}")
    code = np.zeros(pts.shape[0], dtype=np.int32)
    for k, s in enumerate(sheets):
        code |= s.side(pts).astype(np.int32) << k
    return code


def label_pieces(mask, codes):
    """Split each code's voxels into 26-connected pieces (Fig. 6).

    Parameters
    ----------
    mask : (bx, by, bz) bool
        The grain.
    codes : (n,) int
        One code per grain voxel, in C order of ``mask`` (``np.argwhere`` order).

    Returns
    -------
    labels : (bx, by, bz) int32
        0 outside, 1..n_pieces inside; pieces numbered by code, then by
        ``scipy.ndimage.label``'s scan order.
    piece_code : (n_pieces,) int
        The code of each piece (``piece_code[l - 1]`` for label l).
    """
    mask = np.asarray(mask, dtype=bool)
    codes = np.asarray(codes)
    if codes.shape != (int(mask.sum()),):
        raise ValueError(f"codes must have one entry per grain voxel ({int(mask.sum())}), got {codes.shape}")
    code_box = np.zeros(mask.shape, dtype=np.int64)
    code_box[mask] = codes.astype(np.int64) + 1
    labels = np.zeros(mask.shape, dtype=np.int32)
    piece_code = []
    # Strategy: label each code only inside its own bounding box.
    for c, sl in enumerate(ndimage.find_objects(code_box)):
        if sl is None:
            continue
        sub, n = ndimage.label(code_box[sl] == c + 1, structure=_STRUCT26)
        if n == 0:
            continue
        view = labels[sl]
        hit = sub > 0
        view[hit] = sub[hit] + len(piece_code)
        piece_code.extend([c] * n)
    return labels, np.array(piece_code, dtype=np.int64)


def _face_contacts(labels, piece, sl):
    """Faces that ``piece`` shares with each other label, counted inside slice ``sl``."""
    box = labels[sl]
    counts = {}
    for axis in range(3):
        a = np.moveaxis(box, axis, 0)
        lo, hi = a[:-1], a[1:]
        for x, y in ((lo, hi), (hi, lo)):
            sel = (x == piece) & (y != piece) & (y > 0)
            if sel.any():
                for lab, n in zip(*np.unique(y[sel], return_counts=True)):
                    counts[int(lab)] = counts.get(int(lab), 0) + int(n)
    return counts


def _neighbour_contacts(labels, piece, sl):
    """``{label: count}`` of the pieces ``piece`` touches inside slice ``sl``: shared voxel faces
    (:func:`_face_contacts`), or, for a piece that touches others only along edges or corners,
    their voxels among its 26-neighbours; empty when it touches none."""
    counts = _face_contacts(labels, piece, sl)
    if counts:
        return counts
    box = labels[sl]
    near = ndimage.binary_dilation(box == piece, structure=_STRUCT26)
    others = box[near & (box != piece) & (box > 0)]
    return {int(k): int(v) for k, v in zip(*np.unique(others, return_counts=True))}


def merge_small(labels, min_voxels):
    """Join pieces smaller than ``min_voxels`` to the neighbour they share most faces with.

    The smallest piece goes first (ties: lowest label); its neighbour is the label with
    the most shared voxel faces (ties: the larger piece, then the lowest label); a piece
    touching others only along edges or corners counts their voxels among its 26-neighbours.
    Repeats until every piece has at least ``min_voxels`` voxels or one piece is left.
    No voxel is dropped.

    Parameters
    ----------
    labels : (bx, by, bz) int
        0 outside, 1..n pieces (not changed).
    min_voxels : int

    Returns
    -------
    (bx, by, bz) int32
        Relabelled 1..m consecutively, surviving pieces in the order of their
        original labels.
    """
    lab = np.array(labels, dtype=np.int32, copy=True)
    n = int(lab.max())
    sizes = np.bincount(lab.ravel(), minlength=n + 1).astype(np.int64)
    sizes[0] = 0
    alive = set(int(i) for i in np.flatnonzero(sizes))
    boxes = [None] + list(ndimage.find_objects(lab, max_label=n))
    while len(alive) > 1:
        small = [i for i in alive if sizes[i] < min_voxels]
        if not small:
            break
        piece = min(small, key=lambda i: (sizes[i], i))
        grown = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in boxes[piece])
        counts = _neighbour_contacts(lab, piece, grown)
        if not counts:  # cannot happen for pieces of one 26-connected grain
            raise ValueError(f"piece {piece} of {sizes[piece]} voxels touches no other piece")
        target = max(counts, key=lambda k: (counts[k], sizes[k], -k))
        view = lab[grown]
        view[view == piece] = target
        boxes[target] = tuple(
            slice(min(a.start, b.start), max(a.stop, b.stop)) for a, b in zip(boxes[target], boxes[piece])
        )
        sizes[target] += sizes[piece]
        sizes[piece] = 0
        alive.discard(piece)
    remap = np.zeros(n + 1, dtype=np.int32)
    remap[sorted(alive)] = np.arange(1, len(alive) + 1, dtype=np.int32)
    return remap[lab]


def mechanism(masses, parent_mass, *, fines_mass=0.0):
    """Name the breakage mechanism (docs/design.md §5).

    ``"fragmentation"``: three or more pieces; ``"chipping"``: two pieces, one lighter
    than :data:`CHIP_FRACTION` of the parent, or one piece and fines (a chip below the
    minimum fragment); ``"splitting"``: two pieces of similar size; ``"comminution"``:
    no piece, all fines; ``"none"``: one piece and no fines.
    """
    m = np.asarray(masses, dtype=np.float64)
    if m.size == 0 and fines_mass > 0.0:
        return "comminution"
    if m.size == 1 and fines_mass > 0.0:
        return "chipping"
    if m.size >= 3:
        return "fragmentation"
    if m.size == 2:
        return "chipping" if m.min() < CHIP_FRACTION * float(parent_mass) else "splitting"
    return "none"


def separate_siblings(particles, *, tolerance=1e-3, iterations=4):
    """Move the surface nodes of sibling fragments out of each other's fields, in place.

    Fragments share their parent's grid frame and their voxels do not overlap, but a
    small fragment is smoothed less than a large one (its smoothing is capped by its
    thickness), so at their common fracture face its zero level can bulge a fraction of
    a voxel into its sibling. A node of one inside the other would be a spring that
    breaking made — energy from nothing. Each node deeper than ``tolerance`` voxels in
    a sibling is moved along the sibling's outward normal onto its surface, a Newton
    step on the sibling's field repeated up to ``iterations`` times, at most a voxel
    each; nodes elsewhere (and faces that match, as between equally smoothed pieces) do
    not move.

    Parameters
    ----------
    particles : sequence of ImageParticle
        The fragments of one parent (same voxel size and grid frame); their ``nodes``
        (and nothing else) are replaced.

    Returns
    -------
    int
        Number of nodes moved.
    """
    parts = list(particles)
    if len(parts) < 2:
        return 0
    # each its own voxel size: a re-sampled piece is imaged finer than its siblings
    boxes = [(p.field_origin, p.field_origin + p.voxel_size * (np.array(p.field.shape) - 1)) for p in parts]
    moved = 0
    for a, pa in enumerate(parts):
        pts = pa.body_to_grid(pa.nodes)
        hit = np.zeros(pts.shape[0], dtype=bool)
        for b, pb in enumerate(parts):
            if b == a or np.any(boxes[a][1] < boxes[b][0]) or np.any(boxes[b][1] < boxes[a][0]):
                continue
            h = pb.voxel_size
            for _ in range(iterations):
                d, g = _field_trilinear(pb, pts)
                inside = d > tolerance * h
                if not inside.any():
                    break
                gi = g[inside]
                gn = np.einsum("ij,ij->i", gi, gi)
                ok = gn > 0.0
                step = np.zeros_like(gi)
                step[ok] = (d[inside][ok] / gn[ok])[:, None] * gi[ok]
                length = np.linalg.norm(step, axis=1, keepdims=True)
                step *= np.minimum(1.0, h / np.maximum(length, 1e-300))
                pts[inside] -= step
                hit |= inside
        if hit.any():
            new = pa.grid_to_body(pts)
            new.flags.writeable = False
            pa.nodes = new
            moved += int(hit.sum())
    return moved


def keep_out(fragments, parent, *, walls=(), bodies=(), tolerance=1e-3, iterations=4):
    """Move the fragments' new surface nodes out of the walls and bodies around them, in place.

    A fragment keeps its parent's surface nodes (and their springs) as they are; its new
    nodes, on the fracture faces, sample surface the parent's nodes did not. Where the
    parent pressed into a neighbour between its nodes (a corner between two nodes), a new
    node can start deep inside it: a spring that breaking made, energy from nothing. Each
    new node deeper than ``tolerance`` voxels in a wall or a given body is moved along
    that obstacle's outward normal onto its surface; inherited nodes do not move.

    Parameters
    ----------
    fragments : sequence of Fragment
        Their particles' ``nodes`` are replaced.
    parent : ImageParticle
        Whose nodes the fragments inherited (a node is new when no parent node lies
        within a thousandth of a voxel of it, in the common grid frame).
    walls : sequence of (point (3,), normal (3,))
        World planes, normals unit and pointing into the domain.
    bodies : sequence of (ImageParticle, pos (3,), rot (3, 3))
        Neighbours in the world (position m, body → world rotation).
    tolerance : float
        Overlap left alone, voxels (its spring's energy is negligible).
    iterations : int
        Newton steps on a body's field, at most a voxel each.

    Returns
    -------
    int
        Number of nodes moved.
    """
    from scipy.spatial import cKDTree

    if not fragments:
        return 0
    h = parent.voxel_size
    tree = cKDTree(parent.body_to_grid(parent.nodes))
    moved = 0
    for f in fragments:
        p = f.particle
        world = f.pos + p.nodes @ f.rot.T
        dist, _ = tree.query(p.body_to_grid(p.nodes))
        new = dist > 1e-3 * h
        if not new.any():
            continue
        hit = np.zeros(world.shape[0], dtype=bool)
        for point, normal in walls:
            n = np.asarray(normal, dtype=np.float64)
            depth = -(world - np.asarray(point, dtype=np.float64)) @ n
            inside = new & (depth > tolerance * h)
            if inside.any():
                world[inside] += depth[inside][:, None] * n
                hit |= inside
        for other, opos, orot in bodies:
            opos = np.asarray(opos, dtype=np.float64)
            orot = np.asarray(orot, dtype=np.float64)
            for _ in range(iterations):
                d, g = other.distance((world - opos) @ orot)
                inside = new & (d > tolerance * h)
                if not inside.any():
                    break
                gw = g[inside] @ orot.T  # body → world, points into the other body
                gn = np.einsum("ij,ij->i", gw, gw)
                step = np.zeros_like(gw)
                ok = gn > 0.0
                step[ok] = (d[inside][ok] / gn[ok])[:, None] * gw[ok]
                length = np.linalg.norm(step, axis=1, keepdims=True)
                step *= np.minimum(1.0, h / np.maximum(length, 1e-300))
                world[inside] -= step
                hit |= inside
        if hit.any():
            nodes = (world - f.pos) @ f.rot
            nodes.flags.writeable = False
            p.nodes = nodes
            moved += int(hit.sum())
    return moved


def _field_trilinear(particle, points_grid):
    return _field.trilinear(particle.field, particle.field_origin, particle.voxel_size, points_grid)


def make_fragments(parent, grain, labels, *, pos, rot, vel, angvel, strength, weibull_m, allow_partial=False,
                   resample_voxels=None):
    """One new particle per label, placed and moving as the parent's voxels were (§2.2.3).

    Each fragment is an :class:`ImageParticle` built from its voxels (the parent's
    voxel size, density, smoothing options and node spacing) on the parent's grid frame. Its
    world centroid is ``pos + rot @ parent.grid_to_body(c_frag)``, its body → world
    rotation ``rot @ parent.axes.T @ frag.axes``, its velocity ``v + ω × (x_frag − pos)``,
    its angular velocity ω, its strength ``σ_B (d_frag/d_parent)^(−3/m)`` (Eq. 16).
    Total mass and linear momentum are conserved (to rounding).

    Parameters
    ----------
    parent : ImageParticle
    grain : GrainVoxels
        The parent's voxels; ``labels`` is on its box.
    labels : (bx, by, bz) int
        0 outside, 1..n fragments; every grain voxel labelled (unless
        ``allow_partial``).
    pos : (3,) float
        Parent's world centroid, m.
    rot : (3, 3) float
        Parent's body → world rotation.
    vel, angvel : (3,) float
        Parent's world velocity (m/s) and angular velocity (rad/s).
    strength : float
        Parent's σ_B, Pa.
    weibull_m : float
        Weibull modulus of Eq. 16.
    allow_partial : bool
        Some grain voxels may be unlabelled (0): they leave as fines
        (:func:`fines_of_pieces`), the caller accounts for them.
    resample_voxels : float or None
        A piece fewer voxels across than this (volume-equivalent) is re-sampled finer
        from the parent's smooth field (:func:`idem_yade.breakage.resample.resample_piece`),
        with the mass of its voxels; its velocity is that of its voxels' centroid, so
        the linear momentum stays exact. None: every piece at the parent's voxel size.

    Returns
    -------
    tuple of Fragment
        In label order.

    Raises
    ------
    UnresolvedPiece
        A piece has no surface at this voxel size and no other piece to join.
    """
    labels = np.asarray(labels)
    if labels.shape != grain.mask.shape:
        raise ValueError(f"labels must have the box shape {grain.mask.shape}, got {labels.shape}")
    if np.any((labels > 0) & ~grain.mask):
        raise ValueError("labels must be 0 outside the grain's voxels")
    if not allow_partial and np.any((labels == 0) & grain.mask):
        raise ValueError("labels must be > 0 on every grain voxel (or pass allow_partial=True)")
    pos = np.asarray(pos, dtype=np.float64).reshape(3)
    rot = np.asarray(rot, dtype=np.float64).reshape(3, 3)
    vel = np.asarray(vel, dtype=np.float64).reshape(3)
    angvel = np.asarray(angvel, dtype=np.float64).reshape(3)
    h = parent.voxel_size
    labels = np.array(labels, dtype=np.int32, copy=True)

    coarse_centre = {}

    def build(lab, sl):
        start = np.array([s.start for s in sl])
        piece = labels[sl] == lab
        n = int(piece.sum())
        k = 1 if resample_voxels is None else _rs.resample_factor(n, resample_voxels)
        coarse_centre.pop(lab, None)
        if k > 1:
            coarse_centre[lab] = grain.origin + h * (start + np.argwhere(piece).mean(axis=0))
            return _rs.resample_piece(parent, piece, grain.origin + h * start, factor=k,
                                      mass=parent.density * n * h**3)
        return ImageParticle.from_mask(
            labels[sl] == lab,
            h,
            density=parent.density,
            smoothing=parent.smoothing,
            curvature_correction=parent.curvature_correction,
            normal_smoothing=parent.normal_smoothing,
            node_spacing=parent.node_spacing,
            origin=grain.origin + h * start,
            parent=parent,  # keeps the parent's nodes on the fragment's outer surface
        )

    # A piece with no surface of its own (a sliver where the parent's smoothed field is
    # already outside: bounded by it, its field never reaches zero) joins the neighbour it
    # shares most faces with (or, touching only along edges or corners, the most
    # 26-neighbours), as a piece below the minimum does, and that one is rebuilt. A piece
    # with no neighbour (the one piece left of a chipping into fines) is UnresolvedPiece.
    cache = {}
    while True:
        boxes = ndimage.find_objects(labels)
        failed = None
        for lab, sl in enumerate(boxes, start=1):
            if sl is None or lab in cache:
                continue
            try:
                cache[lab] = build(lab, sl)
            except ValueError as exc:
                failed = (lab, sl, exc)
                break
        if failed is None:
            break
        lab, sl, exc = failed
        grown = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in sl)
        counts = _neighbour_contacts(labels, lab, grown)
        if not counts:
            raise UnresolvedPiece(f"a piece of {int((labels == lab).sum())} voxels has no surface of its own ({exc}) "
                                  "and touches no other piece") from exc
        target = max(counts, key=lambda k: (counts[k], -k))
        log.info("fragment of %d voxels has no surface of its own (%s): it joins its neighbour",
                 int((labels == lab).sum()), exc)
        labels[labels == lab] = target
        cache.pop(target, None)
    built = [cache[lab] for lab in sorted(cache)]
    centres = [coarse_centre.get(lab, cache[lab].centroid) for lab in sorted(cache)]
    n_moved = separate_siblings(built)
    if n_moved:
        log.debug("moved %d fragment nodes out of their siblings", n_moved)
    out = []
    for frag, c_voxels in zip(built, centres):
        r_world = rot @ parent.grid_to_body(frag.centroid[None, :])[0]
        f_pos = pos + r_world
        f_rot = rot @ parent.axes.T @ frag.axes
        # the velocity of the piece's voxels' centroid: the momenta add up to the parent's exactly
        # (a re-sampled piece's own centroid is a fraction of a voxel away from it)
        f_vel = vel + np.cross(angvel, rot @ parent.grid_to_body(c_voxels[None, :])[0])
        f_strength = size_effect_strength(strength, frag.equivalent_diameter, parent.equivalent_diameter, weibull_m)
        arrays = [f_pos, f_rot, f_vel, angvel.copy()]
        for a in arrays:
            a.flags.writeable = False
        out.append(
            Fragment(
                particle=frag,
                pos=arrays[0],
                rot=arrays[1],
                vel=arrays[2],
                angvel=arrays[3],
                strength=float(f_strength),
                n_voxels=int(frag.n_voxels),
                mass=float(frag.mass),
            )
        )
    return tuple(out)
