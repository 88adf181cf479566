"""Material below the minimum fragment that stays in the mechanics: chips and their fine bodies (docs/design.md §5).

A broken grain's voxels that end in no fragment (the chips below the minimum fragment, or
the whole grain when it is comminuted) are cut into **chips** (:func:`chips_of_voxels`):
26-connected pieces, the larger ones cut by a lattice below the minimum fragment. With
``BreakageConfig(fines="bodies")`` (an option; the default is still ``"vanish"``, see docs/performance.md) each chip becomes one **fine body**
(:func:`fine_body`): an unbreakable sphere that carries load with the contact law every
grain has, fitted inside its chip's voxels and outside the sibling fragments
(:func:`fit_to_siblings`).

- **Why spheres.** A fine body is never broken again, so it needs no inside to be
  resolved (no stress field, no fracture path); what it must do is touch its neighbours
  and walls with the contact law of the grains and be cheap, because a crushed pack makes
  many of them. An :class:`~idem_yade.particles.particle.ImageParticle` of a sphere mask
  :data:`FINE_VOXELS` voxels across does both: every host, the checkpoints, the VTK
  frames and the renderings take it as they take any grain, and it has few nodes. Its
  shape is not the chip's (a chip's shape below the minimum fragment is not resolved by
  the image anyway).
- **Mass and momentum exact.** The body's mass is the chip's voxels' ``ρ n h³`` (kept
  by the density ``mass / V_sphere``, as re-sampled fragments are), its velocity the
  velocity of the parent's rigid motion at the chip's centroid (``v + ω × (c − x)``), its
  angular velocity the parent's. The linear momentum is then exact, and so is the mass
  in bodies, to rounding.
- **No overlap.** The sphere sits at the chip's centroid with the chip's equal-volume
  radius, shrunk to fit inside the chip's voxels (the distance from the centroid to the
  nearest voxel that is not the chip's, less :data:`FINE_MARGIN` voxel) and outside the
  sibling fragments' smoothed fields (which fill a chip's notch a little): it cannot reach
  the sibling fragments or chips. A chip whose centroid is
  outside it or too close to its edge (a curved sliver) gets its sphere at its deepest
  voxel instead (``Chip.at_centroid`` False; the centroid moves by less than the chip's
  size, the momentum stays exact).
- **True size.** A shrunk sphere is denser than the material, not smaller in the
  accounts: :attr:`Chip.volume` (the chip's voxels, ``mass / ρ``) is what the grading
  and B_r count (the bodies' ``meta["volume"]``, :func:`true_diameter`), and the void
  ratio's solids are the initial mass over the density, now all in bodies.

Nothing here knows about engines; :mod:`idem_yade.runner.loop` books the bodies.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..particles.frames import matrix_to_quat
from ..particles.particle import ImageParticle

__all__ = ["Chip", "FINES_MODES", "FINE_VOXELS", "FINE_MARGIN", "FINE_KIND", "chips_of_voxels", "fine_body",
           "fine_bodies", "fit_to_siblings", "is_fine", "true_diameter"]

log = logging.getLogger(__name__)

#: What the material below the minimum fragment becomes: ``"bodies"`` (unbreakable fine
#: bodies that carry load) or ``"vanish"`` (the default: it leaves the mechanics, booked in
#: the fines record only).
FINES_MODES = ("bodies", "vanish")

#: Voxels across the sphere mask of a fine body (its nodes: about 50 at the default spacing
#: of 2 of its voxels).
FINE_VOXELS = 8

#: Clearance between a fine body's sphere and the chip's voxel boundary, in the parent's
#: voxels (its smoothed surface lies inside its mask; this keeps it off the siblings too).
FINE_MARGIN = 0.1

#: ``meta["kind"]`` of a fine body (grains have none, or ``"grain"``).
FINE_KIND = "fine"


def is_fine(meta):
    """Whether a body of this ``meta`` is a fine body (unbreakable, never checked for breakage)."""
    return bool(meta) and (meta.get("kind") == FINE_KIND or bool(meta.get("unbreakable", False)))


@dataclass(frozen=True)
class Chip:
    """One 26-connected piece of a broken grain below the minimum fragment, in the world frame.

    Attributes
    ----------
    n_voxels : int
        Voxels of the parent it holds.
    volume : float
        Its voxels' volume ``n h³``, m³ (its true size).
    mass : float
        ``ρ n h³``, kg.
    centroid : (3,) float64
        World centroid of its voxels, m.
    vel : (3,) float64
        Velocity of the parent's rigid motion at the centroid, m/s.
    angvel : (3,) float64
        The parent's angular velocity, rad/s.
    place : (3,) float64
        Where its fine body's centre goes, world frame, m: the centroid, or its deepest voxel.
    place_grid : (3,) float64
        The same point in the parent's grid frame, m (which fragments and fine bodies share).
    grid_rotation : (3, 3) float64
        The parent's grid → world rotation.
    radius : float
        The fine body's radius, m: the equal-volume radius, shrunk to fit inside the chip's voxels.
    at_centroid : bool
        Whether ``place`` is the centroid.
    voxels_grid : (n, 3) float64 or None
        Its voxels' centres in the parent's grid frame, m (for :func:`fit_to_siblings`).
    voxel_size : float
        The parent's voxel size, m.
    """

    n_voxels: int
    volume: float
    mass: float
    centroid: np.ndarray
    vel: np.ndarray
    angvel: np.ndarray
    place: np.ndarray
    place_grid: np.ndarray
    grid_rotation: np.ndarray
    radius: float
    at_centroid: bool
    voxels_grid: np.ndarray | None = None
    voxel_size: float = 0.0

    @property
    def diameter(self):
        """Volume-equivalent diameter of the chip's voxels, m."""
        return (6.0 * self.volume / math.pi) ** (1.0 / 3.0)


def _clearance(inside, point):
    """Distance (voxels) from ``point`` (index coordinates) to the nearest voxel cube not in ``inside``
    (``inside`` padded by at least one voxel, so its border voxels are outside)."""
    out = np.argwhere(~inside).astype(np.float64)
    d = np.maximum(np.abs(out - point) - 0.5, 0.0)
    return float(np.sqrt(np.min(np.sum(d * d, axis=1))))


_CONNECT = np.ones((3, 3, 3), dtype=bool)


def _pieces(box, max_voxels):
    """``(mask, start)`` of each chip of the voxels ``box`` (a bool grid with a free border): its 26-connected
    pieces, each cut by a cubic lattice of cells of a³ <= ``max_voxels`` voxels (a an integer; anchored at the
    piece's low corner) when it is larger; ``mask`` is on the piece's box grown by a voxel, whose low corner is
    ``start`` (int index of ``box``)."""
    labels, _ = ndimage.label(box, structure=_CONNECT)
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        sl = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in sl)
        own = labels[sl] == k
        start = np.array([s.start for s in sl], dtype=np.int64)
        n = int(own.sum())
        if max_voxels is None or n <= max_voxels:
            yield own, start
            continue
        a = max(1, int(math.floor(float(max_voxels) ** (1.0 / 3.0) + 1e-9)))  # the cell's side: a³ <= max_voxels
        grid = np.indices(own.shape).reshape(3, -1).T
        cell = (grid - 1) // a  # (the box's first row is the free border)
        key = (cell[:, 0] * 4096 + cell[:, 1]) * 4096 + cell[:, 2]
        key = key.reshape(own.shape)
        for c in np.unique(key[own]):
            sub, _ = ndimage.label(own & (key == c), structure=_CONNECT)
            for j, ssl in enumerate(ndimage.find_objects(sub), start=1):
                ssl = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in ssl)
                yield sub[ssl] == j, start + np.array([s.start for s in ssl], dtype=np.int64)


def chips_of_voxels(parent, index, *, pos, rot, vel, angvel, max_voxels=None):
    """The chips of some voxels of ``parent``, each with its fine body's place and radius.

    A chip is a 26-connected piece of the voxels; one larger than ``max_voxels`` (a
    comminuted grain, or chips that touch) is cut by a cubic lattice of cells of at most
    ``max_voxels`` voxels (a whole number across) into pieces below the minimum fragment, so that every fine body
    is at most the minimum fragment, each inside its own voxels.

    Parameters
    ----------
    parent : ImageParticle
    index : (n, 3) int
        Indices of the voxels into ``parent.mask``.
    pos : (3,) float
        Parent's world centroid, m.
    rot : (3, 3) float
        Parent's body → world rotation.
    vel, angvel : (3,) float
        Parent's world velocity (m/s) and angular velocity (rad/s).
    max_voxels : int or None
        The largest chip, voxels (the minimum fragment's); None: no cut.

    Returns
    -------
    tuple of Chip
        Largest first.
    """
    idx = np.asarray(index, dtype=np.int64).reshape(-1, 3)
    if idx.shape[0] == 0:
        return ()
    pos = np.asarray(pos, dtype=np.float64).reshape(3)
    rot = np.asarray(rot, dtype=np.float64).reshape(3, 3)
    vel = np.asarray(vel, dtype=np.float64).reshape(3)
    w = np.asarray(angvel, dtype=np.float64).reshape(3)
    h = parent.voxel_size
    lo = idx.min(axis=0) - 1
    shape = tuple(idx.max(axis=0) - lo + 2)
    box = np.zeros(shape, dtype=bool)
    box[tuple((idx - lo).T)] = True
    chips = []
    for own, start in _pieces(box, max_voxels):
        loc = np.argwhere(own).astype(np.float64)
        nv = loc.shape[0]
        c_loc = loc.mean(axis=0)
        r_eq = (3.0 * nv / (4.0 * math.pi)) ** (1.0 / 3.0)  # voxels
        off = start.astype(np.float64) + lo
        # the centroid's clearance inside the chip's voxels (0 when it is outside them)
        inside_c = bool(own[tuple(np.clip(np.rint(c_loc).astype(int), 0, np.array(own.shape) - 1))])
        clear = _clearance(own, c_loc) if inside_c else 0.0
        at_c = clear - FINE_MARGIN >= min(r_eq, 0.5 - FINE_MARGIN)
        place_loc = c_loc
        if not at_c:  # the deepest voxel (a voxel centre clears at least half a voxel)
            depth = ndimage.distance_transform_edt(own)
            place_loc = np.array(np.unravel_index(int(np.argmax(depth)), own.shape), dtype=np.float64)
            clear = _clearance(own, place_loc)
        radius = min(r_eq, clear - FINE_MARGIN) * h
        grid = parent.field_origin + h * (off + np.stack([c_loc, place_loc]))
        world = pos + parent.grid_to_body(grid) @ rot.T
        c, place = world
        vc = vel + np.cross(w, c - pos)
        g_rot = rot @ parent.axes.T
        pg = grid[1].copy()
        wc = w.copy()
        vox = parent.field_origin + h * (off + loc)
        for a in (c, place, vc, pg, wc, g_rot, vox):
            a.flags.writeable = False
        chips.append(Chip(n_voxels=int(nv), volume=float(nv * h**3), mass=float(parent.density * nv * h**3),
                          centroid=c, vel=vc, angvel=wc, place=place, place_grid=pg, grid_rotation=g_rot,
                          radius=float(radius), at_centroid=at_c, voxels_grid=vox, voxel_size=float(h)))
    chips.sort(key=lambda ch: -ch.n_voxels)
    moved = sum(not ch.at_centroid for ch in chips)
    if moved:
        log.debug("%d of %d chips too thin at their centroid: their fine bodies sit at their deepest voxel",
                  moved, len(chips))
    return tuple(chips)


#: Candidate centres a chip's fine body is tried at (its centroid, then its deepest voxels).
FIT_CANDIDATES = 64

#: The least radius of a fine body, in the parent's voxels; a chip with less room anywhere
#: joins its nearest chip (mass, volume and momentum added).
FIT_MIN_ROOM = 0.05


def _room(ch, siblings):
    """``(candidates (k, 3) grid m, room (k,) voxels)``: the radius a sphere may have at each candidate centre
    of ``ch``: inside its voxels and outside every sibling's field (its distance ``-D / |∇D|``), less
    :data:`FINE_MARGIN`."""
    from ..particles.field import trilinear

    h = ch.voxel_size
    vox = np.asarray(ch.voxels_grid, dtype=np.float64)
    base = vox.min(axis=0) - h
    idx = np.rint((vox - base) / h).astype(np.int64)
    own = np.zeros(tuple(idx.max(axis=0) + 2), dtype=bool)
    own[tuple(idx.T)] = True
    depth = ndimage.distance_transform_edt(own)[tuple(idx.T)]
    cand = np.vstack([vox.mean(axis=0), vox[np.argsort(-depth, kind="stable")[:FIT_CANDIDATES]]])
    loc = (cand - base) / h
    cell = np.clip(np.rint(loc).astype(np.int64), 0, np.array(own.shape) - 1)
    room = np.array([_clearance(own, q) if own[tuple(k)] else 0.0 for q, k in zip(loc, cell)])
    for sib in siblings:
        d, g = trilinear(sib.field, sib.field_origin, sib.voxel_size, cand)
        room = np.minimum(room, -d / np.maximum(np.linalg.norm(g, axis=1), 0.5) / h)
    return cand, room - FINE_MARGIN


def fit_to_siblings(chips, siblings):
    """The chips with their fine bodies' centres and radii fitted outside the sibling fragments' fields too.

    A fragment's smoothed field reaches a little beyond its voxels where a chip left a notch
    (a concave edge fills in), so a sphere inside the chip's voxels alone may start inside
    it. Each chip's body goes to its centroid if the room there is at least its
    equal-volume radius (or 0.4 voxel), else to the candidate with the most room
    (:data:`FIT_CANDIDATES` of its deepest voxels), its radius the room there (at most the
    equal-volume radius). A chip with less than :data:`FIT_MIN_ROOM` voxel of room
    anywhere joins the nearest chip that has room: mass, volume and momentum add up, so
    both stay exact.

    Parameters
    ----------
    chips : sequence of Chip
    siblings : sequence of ImageParticle
        The fragments of the same breakage, on the parent's grid frame.

    Returns
    -------
    tuple of Chip
    """
    import dataclasses

    if not siblings:
        return tuple(chips)
    placed, lost = [], []
    for ch in chips:
        if ch.voxels_grid is None:
            placed.append(ch)
            continue
        cand, room = _room(ch, siblings)
        r_eq = (3.0 * ch.n_voxels / (4.0 * math.pi)) ** (1.0 / 3.0)
        k = 0 if room[0] >= min(r_eq, 0.4) else int(np.argmax(room))
        if room[k] < FIT_MIN_ROOM:
            lost.append(ch)
            continue
        g = np.asarray(ch.grid_rotation)
        pg = cand[k].copy()
        place = np.asarray(ch.place) + g @ (pg - np.asarray(ch.place_grid))
        for a in (pg, place):
            a.flags.writeable = False
        placed.append(dataclasses.replace(ch, place=place, place_grid=pg, at_centroid=k == 0,
                                          radius=float(min(r_eq, room[k]) * ch.voxel_size)))
    if lost and not placed:  # no chip has room: the largest keeps the least radius (logged)
        big = max(lost, key=lambda c: c.n_voxels)
        log.warning("no chip of %d has room for a fine body outside its siblings: one of %.3g m radius",
                    len(lost), FIT_MIN_ROOM * big.voxel_size)
        placed.append(dataclasses.replace(big, radius=FIT_MIN_ROOM * big.voxel_size))
        lost.remove(big)
    for ch in lost:
        j = int(np.argmin([np.linalg.norm(np.asarray(p.centroid) - ch.centroid) for p in placed]))
        p = placed[j]
        m = p.mass + ch.mass
        c = (p.mass * np.asarray(p.centroid) + ch.mass * np.asarray(ch.centroid)) / m
        v = (p.mass * np.asarray(p.vel) + ch.mass * np.asarray(ch.vel)) / m
        for a in (c, v):
            a.flags.writeable = False
        placed[j] = dataclasses.replace(p, n_voxels=p.n_voxels + ch.n_voxels, volume=p.volume + ch.volume, mass=m,
                                        centroid=c, vel=v, at_centroid=False, voxels_grid=None)
    if lost:
        log.debug("%d chips without room outside their siblings joined their nearest chip", len(lost))
    return tuple(placed)


_TEMPLATE = {}


def _sphere_mask(n):
    if n not in _TEMPLATE:
        r = n / 2.0
        g = np.arange(n) + 0.5 - r
        x, y, z = np.meshgrid(g, g, g, indexing="ij")
        _TEMPLATE[n] = x * x + y * y + z * z <= r * r
        # the bounding radius of its smoothed surface, in its voxels (scale-free)
        probe = ImageParticle.from_mask(_TEMPLATE[n], 1.0, density=1.0, min_voxels_across=0)
        _TEMPLATE[(n, "radius")] = probe.bounding_radius
    return _TEMPLATE[n], _TEMPLATE[(n, "radius")]


def fine_body(chip, *, voxels=FINE_VOXELS):
    """The unbreakable sphere body of a :class:`Chip`: an :class:`ImageParticle` whose nodes reach ``chip.radius``.

    Parameters
    ----------
    chip : Chip
    voxels : int
        Voxels across its sphere mask (>= 4).

    Returns
    -------
    ImageParticle
        Mass ``chip.mass`` exactly (density ``mass / V_sphere``), bounding radius
        ``chip.radius`` (to rounding), on the parent's grid frame (its centroid at
        ``chip.place_grid``, as fragments share it: the contact model hands it the
        springs and the pose a fragment gets); the body's motion is the chip's ``vel``
        and ``angvel``.
    """
    if not (isinstance(voxels, int) and voxels >= 4):
        raise ValueError(f"voxels must be an int >= 4 across the fine body's sphere, got {voxels!r}")
    if not (math.isfinite(chip.radius) and chip.radius > 0.0):
        raise ValueError(f"a fine body needs a positive radius, got {chip.radius!r} m")
    mask, r1 = _sphere_mask(voxels)
    hf = chip.radius / r1
    rho = chip.mass / (int(mask.sum()) * hf**3)
    origin = np.asarray(chip.place_grid, dtype=np.float64) - hf * 0.5 * (voxels - 1)
    p = ImageParticle.from_mask(mask, hf, density=rho, min_voxels_across=0, origin=origin)
    p.mass = float(chip.mass)  # exactly the chip's (rho n hf³ differs from it by rounding only)
    return p


def fine_bodies(part, *, parent_id, meta, siblings=()):
    """The new bodies of a :class:`~idem_yade.breakage.fragment.FinesPart`'s chips, as hosts take them.

    Parameters
    ----------
    part : FinesPart or None
    parent_id : int
        The broken grain's id.
    meta : dict
        The broken grain's meta (``original``, ``generation``, ``original_volume``).
    siblings : sequence of ImageParticle
        The breakage's fragments: the bodies are fitted outside their fields
        (:func:`fit_to_siblings`).

    Returns
    -------
    list of dict
        ``particle``, ``pos`` (m), ``quat`` (body → world), ``vel`` (m/s),
        ``angvel`` (rad/s) and ``meta``: ``kind`` = :data:`FINE_KIND`, ``unbreakable``
        True, ``strength`` inf (Pa), ``volume`` (the chip's voxels, m³: its true size),
        ``parent``, ``generation``, ``original``, ``original_volume``.
    """
    if part is None:
        return []
    gen = int(meta.get("generation", 0)) + 1
    out = []
    for ch in fit_to_siblings(part.chips, list(siblings)):
        p = fine_body(ch)
        g = np.asarray(ch.grid_rotation)
        out.append(dict(  # placed as a fragment is: the parent's grid frame carried by its pose
            particle=p, pos=np.asarray(ch.place) + g @ (p.centroid - ch.place_grid), quat=matrix_to_quat(g @ p.axes),
            vel=np.array(ch.vel), angvel=np.array(ch.angvel),
            meta={"parent": parent_id, "generation": gen, "original": meta.get("original", parent_id),
                  "strength": math.inf, "original_volume": meta.get("original_volume"), "kind": FINE_KIND,
                  "unbreakable": True, "volume": float(ch.volume)},
        ))
    return out


def true_diameter(particle, meta):
    """Volume-equivalent diameter a body counts at in the grading, m: a fine body's chip's (``meta["volume"]``),
    a grain's own."""
    v = meta.get("volume") if meta else None
    if v is None:
        return particle.equivalent_diameter
    return (6.0 * float(v) / math.pi) ** (1.0 / 3.0)
