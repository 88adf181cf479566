"""One image-based sphere crushed between two plates, hosted by YADE (paper Figs. 8–9).

A sphere of 0.75 mm rests on a fixed bottom plate; the top plate comes down at a constant
speed until it has travelled 0.4 mm. YADE holds the bodies and integrates their motion;
idem_yade computes the node contacts (and, with ``breakage=1``, breaks the sphere).

Run it:

    yade yade_scripts/single_sphere.py                           # with the 3D view
    yade -n -x yade_scripts/single_sphere.py grain_voxels=24 max_steps=20000
    yade-batch table.txt yade_scripts/single_sphere.py

Parameters: ``name=value`` arguments, or columns of a yade-batch table.
``yade -n -x yade_scripts/single_sphere.py --help`` lists every one with its default, unit and
meaning: the fields of ``idem_yade.experiments.setups.SingleSphereSetup`` (documented by their
comments) and the script options of ``idem_yade.runner.yade_script.SCRIPT_OPTIONS``.
``debug=1`` raises an error with its traceback (otherwise one line, the traceback in
``<out>/idem_yade_error.log``).
"""

import os
import sys

# find the package from this script's place in the repository, without PYTHONPATH
_ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(sys.argv[0])), ".."))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from idem_yade.runner.yade_script import main  # noqa: E402

simulation = main("single_sphere", sys.argv[1:])
