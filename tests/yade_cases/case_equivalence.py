"""The kicked three-particle scene in YADE (our engine in O.engines), for comparison with the standalone engine.

Part A: ``host.run`` (Python loop), recording every step's contact forces for the first
``n_force`` steps and the states every ``every`` steps. Part B: the same scene again
after ``O.reset()``, run by ``O.run()`` (our PyRunner in O.engines), states recorded by
a PyRunner after NewtonIntegrator every ``every`` steps.

Run: yade -n -x tests/yade_cases/case_equivalence.py OUT.json [n_steps n_force every]
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402

import builtins  # noqa: E402

import yade  # noqa: E402
from yade import O  # noqa: E402

from _scenes import kicked_three_particle  # noqa: E402
from idem_yade.hosts.yade_host import YadeHost  # noqa: E402

n_steps, n_force, every = (int(a) for a in sys.argv[2:5]) if len(sys.argv) > 4 else (3000, 1000, 100)


def build():
    _, scene = kicked_three_particle()
    host, ids = YadeHost.from_scene(scene, shape="none")
    host.install()
    order = sorted(scene.bodies)  # rows of the output: scene body ids, ascending
    rows = [host.ids.index(ids[s]) for s in order]
    wrows = [host.wall_ids.index(ids[s]) for s in sorted(scene.walls)]
    return host, order, rows, wrows


def snapshot(host, rows):
    pos, quat, vel, angvel = host.states()
    return dict(iter=O.iter, pos=pos[rows].tolist(), quat=quat[rows].tolist(), vel=vel[rows].tolist(),
                angvel=angvel[rows].tolist())


# ---- A: Python loop
host, order, rows, wrows = build()
forces, torques, wall_forces, states_a = [], [], [], [snapshot(host, rows)]
for k in range(n_steps):
    host.run(1)
    if k < n_force:
        forces.append(host.last.force[rows].tolist())
        torques.append(host.last.torque[rows].tolist())
        wall_forces.append(host.last.wall_force[wrows].tolist())
    if O.iter % every == 0:
        states_a.append(snapshot(host, rows))
contacts = int(host.last.n_contact_nodes)

# ---- B: O.run with our PyRunner
O.reset()
host, order, rows_b, _ = build()
states_b = [snapshot(host, rows_b)]
# a PyRunner after NewtonIntegrator at O.iter = k sees the state after k + 1 steps
builtins._record = lambda: states_b.append(dict(snapshot(host, rows_b), iter=O.iter + 1))
O.engines = O.engines + [yade.PyRunner(iterPeriod=1, initRun=True, command=f"_record() if (O.iter + 1) % {every} == 0 else None")]
O.run(n_steps, True)

_common.write(dict(scene_ids=order, forces=forces, torques=torques, wall_forces=wall_forces, states=states_a,
                   states_orun=states_b, last_contact_nodes=contacts))
