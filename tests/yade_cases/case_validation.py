"""What the YADE side refuses, and with which message: script options, start-up checks, outputs untouched.

Run: yade -n -x tests/yade_cases/case_validation.py OUT.json PREVIOUS_RUN_DIR

- ``params``: the error of :func:`idem_yade.runner.yade_script.script_params` for bad arguments
  (None when accepted);
- ``run``: the error of :func:`idem_yade.runner.yade_script.run_script` with ``overwrite=1`` into
  PREVIOUS_RUN_DIR (a finished run) for arguments that are refused before the outputs;
- ``overlap``: the messages of the standalone engine and of :class:`YadeSimHost` for the
  same overlapping scenes (a grain in a wall, a grain in a grain).
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402

import numpy as np  # noqa: E402
from yade import O  # noqa: E402

from idem_yade.experiments import setups  # noqa: E402
from idem_yade.experiments.setups import SingleSphereSetup, ThreeParticleSetup  # noqa: E402
from idem_yade.hosts.standalone import StandaloneHost  # noqa: E402
from idem_yade.hosts.yade_host import YadeSimHost  # noqa: E402
from idem_yade.runner.yade_script import run_script, script_params  # noqa: E402

previous = sys.argv[2]
PARAMS = {
    "max_steps_negative": ["max_steps=-5"],
    "steps_nan": ["--steps", "nan"],
    "summary_every_zero": ["summary_every=0"],
    "n_grains_fraction": ["n_grains=1.5"],
    "grain_voxels_inf": ["grain_voxels=inf"],
    "grain_voxels_none": ["grain_voxels=none"],
    "strength_negative_e": ["--strength", "-1e6"],
    "progress_seconds_nan": ["progress_seconds=nan"],
    "checkpoint_every_zero": ["checkpoint_every=0"],
    "resume_without_out": ["resume=1", "out="],
    "fine": ["max_steps=0", "--damping", "5e-1", "grain_voxels=16", "--gravity=0"],
}
params = {}
for label, argv in PARAMS.items():
    experiment = "three_particle" if label == "n_grains_fraction" else "single_sphere"
    try:
        script_params(experiment, argv)
        params[label] = None
    except ValueError as exc:
        params[label] = str(exc)

RUNS = {
    "dt_above_critical": ["dt=1e-6", "dt_mode=fixed", "grain_voxels=12"],
    "min_fragment_voxels": ["min_fragment_voxels= -3"],
    "memory": ["grain_voxels=64"],  # under a 1 MB limit (below)
    "max_steps": ["max_steps=-5"],
}
run = {}
real_available = setups.available_memory
for label, argv in RUNS.items():
    # the memory check under a test limit: a real 1000-voxel grain would need > 100 GB
    setups.available_memory = (lambda **kw: (1e6, "a test limit")) if label == "memory" else real_available
    try:
        run_script("single_sphere", [f"out={previous}", "overwrite=1", "shape=none", *argv])
        run[label] = None
    except ValueError as exc:
        run[label] = str(exc)
    O.reset()
setups.available_memory = real_available

overlap = {}
wall = SingleSphereSetup(grain_voxels=12).build()
wall.bodies[0].pos = wall.bodies[0].pos - np.array([0.0, 0.0, 0.1e-3])  # into the bottom plate
pack = ThreeParticleSetup(grain_voxels=14).build()
pack.bodies[1].pos = pack.bodies[1].pos - np.array([0.0, 0.0, 0.08e-3])  # into the grain below
for label, scene in (("wall", wall), ("grain", pack)):
    msgs = []
    for make in (lambda: StandaloneHost(scene), lambda: YadeSimHost(scene, shape="none")):
        try:
            make()
            msgs.append(None)
        except ValueError as exc:
            msgs.append(str(exc))
        O.reset()
    overlap[label] = msgs

_common.write(dict(params=params, run=run, overlap=overlap))
