"""Your own grain between plates, hosted by YADE: a grain image (.npy, .tif, .h5) crushed between two plates.

The grain of ``grain_image`` (voxel edge ``voxel_size``, m) rests on a fixed bottom plate;
the top plate comes down at ``top_velocity`` until it has travelled
``target_displacement``. YADE holds the bodies and integrates their motion; idem_yade
computes the node contacts and breaks the grain when its stress passes its strength
(:class:`idem_yade.experiments.plates.PlatesSetup`).

Run it:

    yade yade_scripts/plates.py grain_image=grain.npy voxel_size=1e-5          # with the 3D view
    yade -n -x yade_scripts/plates.py grain_image=grain.tif voxel_size=2e-5 strength=45e6 max_steps=20000
    yade -n -x yade_scripts/plates.py --help       # every parameter, its default, unit and meaning
    yade-batch table.txt yade_scripts/plates.py

The same from the command line: ``idem-yade run plates --param grain_image grain.npy
--param voxel_size 1e-5`` (``--engine yade`` for YADE); from Python:
``idem_yade.run(idem_yade.PlatesSetup(grain_image="grain.npy", voxel_size=1e-5), "out/plates")``.
"""

import os
import sys

# find the package from this script's place in the repository, without PYTHONPATH
_ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(sys.argv[0])), ".."))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from idem_yade.runner.yade_script import run_script  # noqa: E402

simulation = run_script("plates", sys.argv[1:])
