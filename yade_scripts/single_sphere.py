"""One image-based sphere crushed between two plates, hosted by YADE (paper Figs. 8–9).

A sphere of 0.75 mm rests on a fixed bottom plate; the top plate comes down at a constant
speed until it has travelled 0.4 mm. YADE holds the bodies and integrates their motion;
idem_yade computes the node contacts (and, with ``breakage=1``, breaks the sphere).

Run it:

    yade yade_scripts/single_sphere.py                           # with the 3D view
    yade -n -x yade_scripts/single_sphere.py grain_voxels=24 max_steps=20000
    yade-batch table.txt yade_scripts/single_sphere.py

Parameters (``name=value`` arguments, or columns of a yade-batch table; see
``idem_yade.experiments.setups.SingleSphereSetup`` and ``idem_yade.runner.yade_script.SCRIPT_OPTIONS``):
strength (45 MPa), density, kn, ks, mu, walls_mu, stiffness, weibull_modulus, dt,
dt_mode, dt_safety, damping, gravity, top_velocity, target_displacement, grain_voxels,
node_spacing, breakage, min_fragment_fraction, min_fragment_size, min_fragment_voxels,
check_interval, output_interval, vtk_interval (s; or check_every, output_every, vtk_every
in steps of dt), diameter; out, overwrite,
keep_partial, resume, max_steps, checkpoint_every, checkpoint_seconds, checkpoint_interval, allow_large_dt,
allow_overlap, shape, progress_seconds, summary, summary_every.
"""

import os
import sys

# find the package from this script's place in the repository, without PYTHONPATH
_ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(sys.argv[0])), ".."))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from idem_yade.runner.yade_script import run_script  # noqa: E402

simulation = run_script("single_sphere", sys.argv[1:])
