"""Oedometric compression of a crushable pack, hosted by YADE (docs/design.md §6, issue 15).

A pack of angular grains — from a grading (``source=grading``: ``n_grains``, ``d50``,
``uniformity`` or ``sieve_sizes``/``sieve_passing``), copies of one grain image
(``source=copies``, ``grain_image``, ``image_voxel_size``) or a labelled CT image
(``source=image``, ``labels``, ``image_voxel_size``) — is packed without overlaps to the
target ``porosity`` in a rigid box (by the standalone engine, before YADE takes over;
``pack_file=FILE.h5`` keeps the pack for the next run), then compressed: strain control
(``loading=strain``: the top wall at ``top_velocity`` to ``target_strain``, ``unload=1``
for the way back) or stress control (``loading=stress``: a servo to each of
``stress_stages``, in Pa; lower values after a higher one unload). YADE holds the bodies
and integrates their motion; idem_yade computes the node contacts and breaks the grains.

Run it:

    yade yade_scripts/oedometer.py                                   # with the 3D view
    yade -n -x yade_scripts/oedometer.py n_grains=27 grain_voxels=12 target_strain=0.01 out=out/oedo
    yade -n -x yade_scripts/oedometer.py source=image labels=scan.tif image_voxel_size=2e-5
    yade-batch table.txt yade_scripts/oedometer.py                   # one run per table line

Parameters: the fields of ``idem_yade.experiments.oedometer.OedometerSetup`` and the
script options of ``idem_yade.runner.yade_script.SCRIPT_OPTIONS`` (``--help`` lists them all).
Outputs: ``out/oedometer/timeseries.h5`` (with the ``oedometer`` table: void ratio,
vertical stress, B_r, grading, coordination number, inertial number), ``vtk/`` and
``plots/`` (among them the compression curve e–log σ_v and the gradings).
"""

import os
import sys

# find the package from this script's place in the repository, without PYTHONPATH
_ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(sys.argv[0])), ".."))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from idem_yade.runner.yade_script import main  # noqa: E402

simulation = main("oedometer", sys.argv[1:])
