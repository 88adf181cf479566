"""Three angular grains compressed in a 1 × 1 × 2.5 mm box, hosted by YADE (paper Figs. 10–21).

The paper's set-up (DESIGN.md §6, Table 1): three angular grains of mean diameter
0.75 mm stacked in the box, the bottom wall fixed, the top wall moving down at a constant
speed until it has travelled 0.4 mm. YADE holds the bodies and integrates their motion;
idem_yade computes the node contacts (and, with ``breakage=1``, breaks the grains).

Run it:

    yade yade_scripts/three_particle.py                          # with the 3D view
    yade -n -x yade_scripts/three_particle.py grain_voxels=24 max_steps=20000
    yade-batch table.txt yade_scripts/three_particle.py          # one run per table line

Parameters (``name=value`` arguments, or columns of a yade-batch table; see
``idem_yade.experiments.setups.ThreeParticleSetup`` and ``idem_yade.runner.yade_script.SCRIPT_OPTIONS``):
strength, density, kn, ks, mu, walls_mu, stiffness, weibull_modulus, dt, dt_mode,
dt_safety, damping, gravity, top_velocity, target_displacement, grain_voxels,
node_spacing, breakage, min_fragment_fraction, min_fragment_size, min_fragment_voxels,
check_interval, output_interval, vtk_interval (s; or check_every, output_every, vtk_every
in steps of dt), box, n_grains, diameter,
diameter_spread, angularity, elongation, grain_seed, orientation_seed; out, overwrite,
keep_partial, resume, max_steps, checkpoint_every, checkpoint_seconds, checkpoint_interval, allow_large_dt,
allow_overlap, shape, progress_seconds, summary, summary_every.

Progress lines give the step, time, top-wall displacement and force, grain count and
steps per second; the run stops at the target displacement.
"""

import os
import sys

# find the package from this script's place in the repository, without PYTHONPATH
_ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(sys.argv[0])), ".."))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from idem_yade.runner.yade_script import run_script  # noqa: E402

simulation = run_script("three_particle", sys.argv[1:])
