"""Your own grain between plates: a grain image (.npy, .tif or .h5) crushed between two plates.

Contract: :class:`PlatesSetup` is a frozen dataclass of physical parameters in SI units
(Table 1 defaults for the material) whose ``grain_image`` is the voxel image of one grain
(an X-ray CT segmentation or a generated grain; read by
:func:`~idem_yade.particles.grains.load_mask`) at ``voxel_size`` metres a voxel. It
builds the scene of :class:`~idem_yade.experiments.setups.SingleSphereSetup` — the grain
on a fixed bottom plate, the top plate on it, moving down at ``top_velocity`` — by
handing that set-up's placement (:meth:`SingleSphereSetup.build`) the grain instead of
the sphere, so that both place a grain between plates the same way.

The image is checked when the set-up is made: a missing file, a non-binary image
(without ``image_threshold``), an empty one, a grain of fewer than
:data:`MIN_GRAIN_VOXELS` voxels across and a ``voxel_size`` that is not a length > 0 are
refused with a ValueError (FileNotFoundError for the file) that names the value. With
``grain_voxels`` > 0 the image is resampled to that many voxels across the grain (a CT
grain of 200 voxels crushed at 48); 0 keeps the image's own resolution (and becomes the
image's own count, rounded: the same count given again keeps the image as it is). When the image
holds several separate solids, the largest is the grain.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

import numpy as np

from ..particles import grains
from ..particles.particle import as_binary_mask
from .setups import _SETUPS, SingleSphereSetup, _number, _particle

__all__ = ["PlatesSetup", "MIN_GRAIN_VOXELS"]

log = logging.getLogger(__name__)

#: The fewest voxels across (volume-equivalent diameter) a grain image may have: below it
#: the signed distance field and the fracture paths do not resolve the grain.
MIN_GRAIN_VOXELS = 8


def _volume_diameter(n_voxels, voxel_size):
    """Volume-equivalent diameter, m, of ``n_voxels`` voxels of edge ``voxel_size`` m."""
    return (6.0 * n_voxels / math.pi) ** (1.0 / 3.0) * voxel_size


@dataclass(frozen=True)
class PlatesSetup(SingleSphereSetup):
    """A grain image of yours crushed between two plates (the set-up of paper Figs. 8–9 with your grain).

    ``diameter`` is not given: it is set from the image (the grain's volume-equivalent
    diameter) and scales the contact law's reference area, as a sphere's does.
    """

    name: str = "plates"
    grain_image: str = ""  # path: the grain's voxel image, .npy, .tif/.tiff or .h5/.hdf5 (non-zero = grain)
    voxel_size: float = 0.0  # m: edge of one voxel of grain_image
    image_dataset: str = ""  # —: the HDF5 dataset of grain_image when the file holds several
    image_threshold: float | None = None  # grey level: voxels above it are the grain (none: the image is binary)
    grain_voxels: int = 0  # voxels: across the grain (volume-equivalent diameter); 0: as imaged, else resampled to it
    diameter: float = 0.0  # m: volume-equivalent diameter of the grain, set from the image (a value given is replaced)
    strength: float = 100.0e6  # Pa: σ_B of the grain (Table 1)

    def __post_init__(self):
        if not isinstance(self.grain_image, (str, os.PathLike)) or not str(self.grain_image):
            raise ValueError(f"grain_image must be the path of a grain image (.npy, .tif, .h5), got "
                             f"{self.grain_image!r}")
        self._set("grain_image", str(self.grain_image))
        v = _number("voxel_size", self.voxel_size)
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"voxel_size must be the edge of a voxel of grain_image, a length > 0 m, got "
                             f"{self.voxel_size!r}")
        self._set("voxel_size", v)
        if self.image_threshold is not None:
            t = _number("image_threshold", self.image_threshold)
            if not math.isfinite(t):
                raise ValueError(f"image_threshold must be a finite grey level (or none), got {self.image_threshold!r}")
            self._set("image_threshold", t)
        mask = self._read_mask()
        n_vox = int(mask.sum())
        across = _volume_diameter(n_vox, 1.0)
        if across < MIN_GRAIN_VOXELS:
            raise ValueError(f"the grain of {self.grain_image!r} is {across:.1f} voxels across ({n_vox} voxels); "
                             f"it needs at least {MIN_GRAIN_VOXELS}")
        # 0: as imaged, the image's own count (rounded); the same count again (a resumed run's) keeps the image too
        own = max(int(round(across)), MIN_GRAIN_VOXELS)
        if not isinstance(self.grain_voxels, bool) and self.grain_voxels in (0, "0"):
            self._set("grain_voxels", own)
        self._set("diameter", _volume_diameter(n_vox, v))
        super().__post_init__()
        zoom = 1.0 if self.grain_voxels == own else self.grain_voxels / across
        object.__setattr__(self, "_zoom", zoom)
        object.__setattr__(self, "_image_shape", tuple(int(s) for s in mask.shape))

    # ------------------------------------------------------------------ the image
    def _read_mask(self):
        """The grain as a bool mask at the image's resolution (the largest solid, cropped)."""
        mask = grains.load_mask(self.grain_image, dataset=self.image_dataset or None, threshold=self.image_threshold)
        mask = as_binary_mask(mask, largest_component=True, name=f"grain_image {self.grain_image!r}")
        nz = np.nonzero(mask)
        return mask[tuple(slice(int(a.min()), int(a.max()) + 1) for a in nz)]

    @property
    def grain_voxel_size(self):
        """Voxel edge of the grain as it is crushed, m: ``voxel_size``, or finer/coarser when resampled."""
        return self.voxel_size / self._zoom

    def grain_mask(self):
        """The grain's mask as it is crushed (resampled to ``grain_voxels`` across if asked) and its voxel size, m."""
        mask = self._read_mask()
        if self._zoom != 1.0:
            from scipy import ndimage

            mask = ndimage.zoom(mask.astype(np.float32), self._zoom, order=1) > 0.5
            mask = as_binary_mask(mask, largest_component=True, name=f"grain_image {self.grain_image!r} resampled")
            log.info("grain image %s resampled by %.3g to %s voxels", self.grain_image, self._zoom, mask.shape)
        return mask, self.grain_voxel_size

    def _grid_voxels(self):
        return [float(np.prod(np.asarray(self._image_shape) * self._zoom + 12.0))]

    def build(self, *, particles=None):
        """The scene: the grain resting on the bottom plate, the top plate on it, moving down.

        The grain is placed by :meth:`SingleSphereSetup.build` (``particles=[grain]``).
        ``particles`` (a list of one ImageParticle) replaces the grain of the image.
        """
        if particles is None:
            self.check_memory()
            mask, h = self.grain_mask()
            particles = [_particle(mask, h, self)]
        return super().build(particles=particles)


_SETUPS["plates"] = PlatesSetup
