"""Particles: a voxel mask in, an :class:`ImageParticle` out (paper §2.1.1).

Contract: a grain enters as a 3D boolean mask (generated here, or loaded from
.npy/.tif/.h5, or one label of a labelled image) and a voxel size in metres. It leaves
as an :class:`ImageParticle`: its signed distance field (D > 0 inside, metres, smoothed,
read by trilinear interpolation), its mass properties (volume m³, mass kg, centroid,
principal moments kg m² and axes) and its surface nodes and normals on D = 0, in the
**body frame** (origin at the centroid, axes along the principal axes). Voxel indices
never leave a particle; what leaves is in metres and says its frame.

Modules, in the order of the data's way:

- :mod:`~idem_yade.particles.grains` — voxel masks: sphere, ellipsoid, seeded angular
  grains; loaders and the binary-mask check.
- :mod:`~idem_yade.particles.field` — signed EDT, smoothing, the trilinear kernel (numba)
  and its numpy reference.
- :mod:`~idem_yade.particles.particle` — :class:`ImageParticle`.
- :mod:`~idem_yade.particles.labels` — labelled images (a segmented CT scan): one grain
  per label, placed where it was imaged.
- :mod:`~idem_yade.particles.shape` — shape descriptors (Eqs. 17–20).
- :mod:`~idem_yade.particles.frames` — quaternions (w, x, y, z; body → world) and
  rotation matrices.
"""

from .grains import MASK_SUFFIXES, angular_grain, ellipsoid, load_mask, require_mask, save_mask, sphere
from .labels import load_labels, particles_from_labels, save_labels
from .particle import ImageParticle, as_binary_mask
from .shape import ShapeDescriptors, describe

__all__ = [
    "ImageParticle",
    "as_binary_mask",
    "sphere",
    "ellipsoid",
    "angular_grain",
    "load_mask",
    "save_mask",
    "require_mask",
    "MASK_SUFFIXES",
    "ShapeDescriptors",
    "describe",
    "load_labels",
    "save_labels",
    "particles_from_labels",
]
