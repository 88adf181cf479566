"""A fragment too small for its parent's voxels, re-sampled on a finer grid from the parent's smooth field (docs/design.md §5).

Contract: :func:`resample_piece` takes the parent :class:`~idem_yade.particles.particle.ImageParticle`,
one piece's voxels (a crop of the parent's grid) and the mass those voxels carry, and
returns a new ``ImageParticle`` imaged ``factor`` times finer, in the parent's grid frame,
of exactly that mass. :func:`resample_factor` says how much finer a piece needs to be
(about :data:`RESAMPLE_VOXELS` voxels across), :func:`resample_bytes` what it costs;
a re-sampling that would not fit in the memory left is refused before it is made
(:class:`ResampleTooLarge`).

Method — the parent's field, sampled finer, restricted to the piece's own voxels:

1. Each of the piece's voxels is split into ``factor³`` sub-voxels (their centres
   ``factor`` per voxel edge, symmetric about the voxel's centre).
2. A sub-voxel is solid where the parent's smooth signed distance field
   (:attr:`ImageParticle.field`, trilinear) is positive at its centre.
3. The fine mask is imaged as any grain is (signed distance, smoothing, nodes).

Why this and not the piece's coarse mask upsampled and re-distanced: the coarse mask
of a small piece is a stack of voxel cubes, and upsampling it keeps its staircase; the
parent's field is smooth (it was built from a larger, better-resolved grain), so the
outer surface of the piece comes out as the parent's surface was, resolved at the fine
voxel. Restricting to the piece's own voxels keeps the fracture faces where the split
put them (at the voxel faces, as a piece imaged at the parent's voxel has them) and
makes sibling pieces disjoint: no overlap is created between them, and none with a
neighbour, since every sub-voxel is inside the parent's surface.

Mass and momentum: the mass is the piece's voxels' (``ρ_parent n h³``), kept exactly by
giving the fine particle the density ``mass / V_fine``; its velocity is taken from the
centroid of the piece's coarse voxels by the caller
(:func:`idem_yade.breakage.fragment.make_fragments`), so the fragments' linear momenta add
up to the parent's exactly, whatever the few-percent shift of the fine centroid.
"""

from __future__ import annotations

import logging
import math
import os

import numpy as np
from scipy import ndimage

from ..particles import field as _field
from ..particles.particle import ImageParticle

__all__ = ["RESAMPLE_VOXELS", "BYTES_PER_FINE_VOXEL", "ResampleTooLarge", "resample_factor", "resample_bytes",
           "fine_mask", "resample_piece"]

log = logging.getLogger(__name__)

#: Voxels across (volume-equivalent diameter) that every body keeps: a piece with fewer is
#: re-sampled finer, enough for its contacts and its own later breakage.
RESAMPLE_VOXELS = 10.0

#: Peak bytes per voxel of a fine grid while the particle is built (mask, distance
#: transform, smoothing, marching cubes): the set-ups' transient figure
#: (:data:`idem_yade.experiments.setups.BYTES_PER_GRID_VOXEL`).
BYTES_PER_FINE_VOXEL = 100


class ResampleTooLarge(MemoryError):
    """A re-sampling would need more memory than this process has left (the estimate and the limit in the message)."""


def resample_factor(n_voxels, target=RESAMPLE_VOXELS):
    """How many times finer a piece of ``n_voxels`` voxels must be imaged to be ``target`` voxels across (int >= 1).

    The piece's size is its volume-equivalent diameter ``(6 n / π)^(1/3)`` voxels; 1 when
    it is ``target`` across already.
    """
    n = int(n_voxels)
    if n < 1:
        raise ValueError(f"n_voxels must be >= 1, got {n_voxels!r}")
    t = float(target)
    if not (math.isfinite(t) and t > 0.0):
        raise ValueError(f"target must be a number of voxels > 0, got {target!r}")
    across = (6.0 * n / math.pi) ** (1.0 / 3.0)
    return max(1, int(math.ceil(t / across * (1.0 - 1e-12))))


def resample_bytes(box_shape, factor, *, smoothing=1.0):
    """Peak memory of re-sampling a piece whose voxels span ``box_shape`` at ``factor``, bytes (on the high side)."""
    pad = max(3, int(math.ceil(3.0 * float(smoothing))) + 2)
    n = 1
    for s in box_shape:
        n *= int(s) * int(factor) + 2 * pad
    return int(n * BYTES_PER_FINE_VOXEL)


def _available_memory():
    """``(bytes or None, source)``: the physical memory free now (``sysconf``), or the cgroup's limit less its
    use if lower. (The set-ups' :func:`idem_yade.experiments.setups.available_memory` is the fuller figure; this
    layer may not import it.)"""
    found = []
    try:
        found.append((os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "free physical memory"))
    except (ValueError, OSError, AttributeError):
        pass
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        with open("/sys/fs/cgroup/memory.current") as f:
            used = int(f.read().strip())
        if limit != "max":
            found.append((int(limit) - used, "cgroup memory.max less memory.current"))
    except (OSError, ValueError):
        pass
    return min(found) if found else (None, "no memory information")


def _check_memory(need, available):
    if available is None:
        available = _available_memory()
    have, source = available
    if have is not None and need > have:
        raise ResampleTooLarge(f"re-sampling a fragment needs about {need / 1e9:.3g} GB, more than the "
                               f"{have / 1e9:.3g} GB this process may still use ({source})")


def fine_mask(parent, piece, origin, factor):
    """The piece's sub-voxels inside the parent's smooth surface (steps 1–2 of the module docstring).

    Parameters
    ----------
    parent : ImageParticle
    piece : (bx, by, bz) bool
        The piece's voxels, a crop of the parent's grid.
    origin : (3,) float
        Parent-grid-frame centre of ``piece[0, 0, 0]``, m.
    factor : int
        Sub-voxels per voxel edge, >= 1.

    Returns
    -------
    mask : (bx k, by k, bz k) bool
    fine_origin : (3,) float
        Parent-grid-frame centre of ``mask[0, 0, 0]``, m.
    """
    k = int(factor)
    if k < 1:
        raise ValueError(f"factor must be a whole number >= 1, got {factor!r}")
    piece = np.asarray(piece, dtype=bool)
    h = parent.voxel_size
    fine = piece
    for ax in range(3):
        fine = np.repeat(fine, k, axis=ax)
    fine = np.array(fine, copy=True)
    o = np.asarray(origin, dtype=np.float64).reshape(3) + h * (-0.5 + 0.5 / k)
    idx = np.argwhere(fine)
    d, _ = _field.trilinear(parent.field, parent.field_origin, h, o + (h / k) * idx)
    keep = (d > 0.0) & (d != _field.OUTSIDE)
    fine[tuple(idx[~keep].T)] = False
    return fine, o


def resample_piece(parent, piece, origin, *, factor, mass, available=None):
    """The piece as a new particle imaged ``factor`` times finer (see the module docstring).

    Parameters
    ----------
    parent : ImageParticle
    piece : (bx, by, bz) bool
        The piece's voxels on the parent's grid (a crop).
    origin : (3,) float
        Parent-grid-frame centre of ``piece[0, 0, 0]``, m.
    factor : int
        Sub-voxels per voxel edge (:func:`resample_factor`), >= 2.
    mass : float
        The mass the piece's voxels carry, kg (kept exactly).
    available : (bytes or None, str) or None
        Memory this process may still use, as
        :func:`idem_yade.experiments.setups.available_memory` gives it; None: the free
        physical memory, or the cgroup's room if less.

    Returns
    -------
    ImageParticle
        Voxel size ``parent.voxel_size / factor``, in the parent's grid frame (its
        ``origin`` is a parent-grid position), density ``mass / volume``, ``mass``
        exactly; its node spacing is the parent's, or two fine voxels if that is finer.

    Raises
    ------
    ResampleTooLarge
        The estimate (:func:`resample_bytes`) exceeds the memory left.
    ValueError
        No sub-voxel of the piece is inside the parent's smooth surface.
    """
    k = int(factor)
    m = float(mass)
    if not (math.isfinite(m) and m > 0.0):
        raise ValueError(f"mass must be a finite positive mass in kg, got {mass!r}")
    piece = np.asarray(piece, dtype=bool)
    _check_memory(resample_bytes(piece.shape, k, smoothing=parent.smoothing), available)
    fine, o = fine_mask(parent, piece, origin, k)
    if not fine.any():
        raise ValueError(f"a piece of {int(piece.sum())} voxels has no sub-voxel inside its parent's surface")
    lab, n = ndimage.label(fine, structure=np.ones((3, 3, 3)))
    if n > 1:  # the smooth surface cut a sliver off: it stays in the body's mass (the density carries it)
        sizes = np.bincount(lab.ravel())[1:]
        fine = lab == (int(np.argmax(sizes)) + 1)
        log.debug("re-sampled piece: kept the largest of %d parts (%d of %d sub-voxels)", n, sizes.max(), sizes.sum())
    hf = parent.voxel_size / k
    rho = m / (int(fine.sum()) * hf**3)
    p = ImageParticle.from_mask(fine, hf, density=rho, smoothing=parent.smoothing,
                                curvature_correction=parent.curvature_correction,
                                normal_smoothing=parent.normal_smoothing,
                                node_spacing=min(parent.node_spacing, 2.0 * hf), origin=o)
    p.mass = m  # exactly what the parent's voxels give (rho n hf³ differs from it by rounding only)
    log.debug("re-sampled a piece of %d voxels %d× finer: %d voxels, %.3g voxels across", int(piece.sum()), k,
              p.n_voxels, p.equivalent_diameter / hf)
    return p
