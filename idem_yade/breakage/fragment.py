"""Fragments of a broken grain: sheet sides, set intersections, 26-connected labelling, tiny-piece merging and new particles (paper §2.2.2–2.2.3, Eq. 15, Fig. 6).

Contract: a split never removes or duplicates a voxel — every voxel of the parent gets
exactly one fragment label, so the fragments' voxel counts (and masses) add up to the
parent's exactly. Labels live on the box of a :class:`~idem_yade.breakage.fracture.GrainVoxels`
(0 = background, 1..n = fragments). New particles share the parent's grid frame, and
are placed in the world by the parent's pose; what leaves this module is in SI units,
world frame for poses and velocities.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..particles.particle import ImageParticle
from .stress import size_effect_strength

__all__ = [
    "CHIP_FRACTION",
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
        counts = _face_contacts(lab, piece, grown)
        if not counts:
            near = ndimage.binary_dilation(lab[grown] == piece, structure=_STRUCT26)
            others = lab[grown][near & (lab[grown] != piece) & (lab[grown] > 0)]
            counts = {int(k): int(v) for k, v in zip(*np.unique(others, return_counts=True))}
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


def mechanism(masses, parent_mass):
    """Name the breakage mechanism (DESIGN.md §5).

    ``"fragmentation"``: three or more pieces; ``"chipping"``: two pieces, one lighter
    than :data:`CHIP_FRACTION` of the parent; ``"splitting"``: two pieces of similar
    size; ``"none"``: fewer than two.
    """
    m = np.asarray(masses, dtype=np.float64)
    if m.size >= 3:
        return "fragmentation"
    if m.size == 2:
        return "chipping" if m.min() < CHIP_FRACTION * float(parent_mass) else "splitting"
    return "none"


def make_fragments(parent, grain, labels, *, pos, rot, vel, angvel, strength, weibull_m):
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
        0 outside, 1..n fragments; every grain voxel labelled.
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

    Returns
    -------
    tuple of Fragment
        In label order.
    """
    labels = np.asarray(labels)
    if labels.shape != grain.mask.shape:
        raise ValueError(f"labels must have the box shape {grain.mask.shape}, got {labels.shape}")
    if np.any((labels > 0) != grain.mask):
        raise ValueError("labels must be > 0 exactly on the grain's voxels")
    pos = np.asarray(pos, dtype=np.float64).reshape(3)
    rot = np.asarray(rot, dtype=np.float64).reshape(3, 3)
    vel = np.asarray(vel, dtype=np.float64).reshape(3)
    angvel = np.asarray(angvel, dtype=np.float64).reshape(3)
    h = parent.voxel_size
    out = []
    for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None:
            continue
        piece = labels[sl] == lab
        start = np.array([s.start for s in sl])
        frag = ImageParticle.from_mask(
            piece,
            h,
            density=parent.density,
            smoothing=parent.smoothing,
            curvature_correction=parent.curvature_correction,
            normal_smoothing=parent.normal_smoothing,
            node_spacing=parent.node_spacing,
            origin=grain.origin + h * start,
            parent=parent,  # keeps the parent's nodes on the fragment's outer surface
        )
        r_world = rot @ parent.grid_to_body(frag.centroid[None, :])[0]
        f_pos = pos + r_world
        f_rot = rot @ parent.axes.T @ frag.axes
        f_vel = vel + np.cross(angvel, r_world)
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
