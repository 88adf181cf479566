"""The time step and wall friction in YADE, for comparison with the standalone engine.

1. A fixed dt far above the stable one is refused before the first step
   (``YadeHost.install``), with both numbers in the message.
2. The squeezed chip (tests/yade_cases/_scenes.py) with the adaptive step: ``O.dt`` and the
   grain's state at every step.
3. The kicked three-particle scene with ``walls_mu`` = 0 and 1: the wall forces of the
   first ``n_wall`` steps.

Run: yade -n -x tests/yade_cases/case_timestep.py OUT.json [n_steps n_wall]
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402

from yade import O  # noqa: E402

from _scenes import kicked_three_particle, squeezed_chip  # noqa: E402
from idem_yade.experiments.setups import SingleSphereSetup  # noqa: E402
from idem_yade.hosts.yade_host import YadeHost, YadeSimHost  # noqa: E402
from idem_yade.mechanics.contact import ContactParams  # noqa: E402

n_steps, n_wall = (int(a) for a in sys.argv[2:4]) if len(sys.argv) > 3 else (1500, 400)
out = {}

# ---- 1: refused before the first step
try:
    YadeSimHost(SingleSphereSetup(grain_voxels=16, dt=1e-6, dt_mode="fixed").build(), shape="none")
    out["refused"] = None
except ValueError as exc:
    out["refused"] = str(exc)
out["iter_after_refusal"] = O.iter
O.reset()

# ---- 2: the adaptive step
scene = squeezed_chip()
host, ids = YadeHost.from_scene(scene, shape="none")
host.install()
rows = []
for _ in range(n_steps):
    host.run(1)
    pos, quat, vel, angvel = host.states()
    rows.append(dict(dt=O.dt, time=O.time, pos=pos[0].tolist(), vel=vel[0].tolist(),
                     dt_critical=host.last.dt_critical, elastic=host.last.elastic_energy))
out["chip"] = rows
O.reset()

# ---- 3: walls_mu
walls = {}
for mu_wall in (0.0, 1.0):
    setup, scene = kicked_three_particle(walls_mu=mu_wall)
    host, ids = YadeHost.from_scene(scene, ContactParams.from_material(scene.material), shape="none")
    host.install()
    wrows = [host.wall_ids.index(ids[s]) for s in sorted(scene.walls)]
    forces = []
    for _ in range(n_wall):
        host.run(1)
        forces.append(host.last.wall_force[wrows].tolist())
    walls[str(mu_wall)] = dict(wall_friction=host.params.wall_friction, forces=forces)
    O.reset()
out["walls"] = walls
_common.write(out)
