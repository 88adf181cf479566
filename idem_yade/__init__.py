"""idem_yade: graph-based 3D breakage of image-based particles for YADE.

The package follows the data's way (docs/design.md §2), one subpackage per stage:

- :mod:`idem_yade.particles` — voxel masks → signed distance field → :class:`ImageParticle`;
- :mod:`idem_yade.mechanics` — scene, node-to-surface contacts, Newton–Euler motion;
- :mod:`idem_yade.breakage` — stress, criterion, Boussinesq field, Dijkstra, fracture
  sheets, fragments (:func:`break_particle`);
- :mod:`idem_yade.experiments` — the paper's set-ups and the oedometer (a crushable pack);
- :mod:`idem_yade.hosts` — the standalone engine and YADE, as hosts of Algorithm 1;
- :mod:`idem_yade.results` — HDF5 time series, VTK, analysis, plots;
- :mod:`idem_yade.runner` (Algorithm 1, :func:`run` and :func:`resume`), :mod:`idem_yade.ensemble`
  (Dask), :mod:`idem_yade.cli` (the ``idem-yade`` command).

Units are SI throughout; quaternions are (w, x, y, z), body → world.

Importing the package sets BLAS to one thread (:mod:`idem_yade._blas`): results are then
the same on any number of CPUs. ``IDEM_YADE_BLAS_THREADS=keep`` leaves it alone.
"""

__version__ = "0.1.0"

from . import _blas

_blas.pin()  # before any particle is built: its principal frame (a 3×3 eigh) follows BLAS's threads

from . import _numba_notice

_numba_notice.install()  # say so when a kernel compiles (python3 -m idem_yade warm-up fills the cache)

from .breakage import BreakageConfig, BreakResult, break_particle
from .experiments import OedometerSetup, PlatesSetup, SingleSphereSetup, ThreeParticleSetup, setup_from_dict
from .particles import ImageParticle, angular_grain, ellipsoid, load_mask, save_mask, sphere
from .runner import Simulation, resume, run

__all__ = [
    "ImageParticle",
    "sphere",
    "ellipsoid",
    "angular_grain",
    "load_mask",
    "save_mask",
    "break_particle",
    "BreakageConfig",
    "BreakResult",
    "ThreeParticleSetup",
    "SingleSphereSetup",
    "PlatesSetup",
    "OedometerSetup",
    "setup_from_dict",
    "run",
    "resume",
    "Simulation",
]
