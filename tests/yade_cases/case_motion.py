"""The kicked three-particle scene in YADE with ``motion="engine"``: our integrator moves the grains.

Part A: ``host.run`` in chunks of ``every`` steps (the kernel on its own thread while the
states go to YADE), with the bulk paths forced on for three grains (``_FEW = 1``):
the host's states, YADE's (``O.bodies``, angular momenta included), ``O.iter``, ``O.time``
and the walls' forces after each chunk. Part B: the same scene run by ``O.run()`` (our
PyRunner in O.engines), states recorded by a PyRunner after it. Part C: ``host.run(1)``
step by step with the per-body paths (three grains, ``_FEW`` as shipped). Part D: a
grain's state changed from the script between two runs. Part E: ``mirror_every=7``, in
chunks of ``every`` steps: the host's states and, after each chunk, YADE's. Part F: the
standalone engine on the same scene in this process.

Run: yade -n -x tests/yade_cases/case_motion.py OUT.json [n_steps every]
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402

import builtins  # noqa: E402

import yade  # noqa: E402
from yade import O  # noqa: E402

from _scenes import kicked_three_particle  # noqa: E402
from idem_yade.hosts import _yade_loop  # noqa: E402
from idem_yade.hosts.yade_host import YadeHost  # noqa: E402

n_steps, every = (int(a) for a in sys.argv[2:4]) if len(sys.argv) > 3 else (3000, 100)
FEW = _yade_loop._FEW


def build(mirror_every=1):
    _, scene = kicked_three_particle()
    host, ids = YadeHost.from_scene(scene, shape="none", motion="engine", mirror_every=mirror_every)
    host.install()
    rows = [host.ids.index(ids[s]) for s in sorted(scene.bodies)]
    wrows = [host.wall_ids.index(ids[s]) for s in sorted(scene.walls)]
    return host, rows, wrows


def snapshot(host, rows, it=None):
    pos, quat, vel, angvel = host.states()
    return dict(iter=O.iter if it is None else it, pos=pos[rows].tolist(), quat=quat[rows].tolist(),
                vel=vel[rows].tolist(), angvel=angvel[rows].tolist())


def yade_snapshot(host, rows):
    """The grains' states as YADE holds them, read body by body."""
    st = [O.bodies[host.ids[r]].state for r in rows]
    return dict(iter=O.iter, time=O.time, pos=[list(s.pos) for s in st],
                quat=[[s.ori[3], s.ori[0], s.ori[1], s.ori[2]] for s in st], vel=[list(s.vel) for s in st],
                angvel=[list(s.angVel) for s in st], angmom=[list(s.angMom) for s in st],
                host_angmom=host._angmom[rows].tolist(),
                wall_forces=[list(O.forces.f(host.wall_ids[r])) for r in wrows_a],
                host_wall_forces=host.last.wall_force[wrows_a].tolist())


def run_chunks(host, rows):
    """``host.run(every)`` to ``n_steps``: the host's states from the start and YADE's after each chunk."""
    states, yade_states = [snapshot(host, rows)], []
    while O.iter < n_steps:
        host.run(every)
        states.append(snapshot(host, rows))
        yade_states.append(yade_snapshot(host, rows))
    return states, yade_states


result = {}
# ---- A: host.run in chunks, bulk paths
_yade_loop._FEW = 1
host, rows, wrows_a = build()
result["engines"] = [type(e).__name__ for e in O.engines]
result["states"], result["yade"] = run_chunks(host, rows)

# ---- B: O.run with our PyRunner
O.reset()
host, rows_b, _ = build()
states_b = [snapshot(host, rows_b)]
builtins._record = lambda: states_b.append(snapshot(host, rows_b, O.iter + 1))
O.engines = O.engines + [yade.PyRunner(iterPeriod=1, initRun=True,
                                       command=f"_record() if (O.iter + 1) % {every} == 0 else None")]
O.run(n_steps, True)
result["states_orun"] = states_b

# ---- C: one step at a time, per-body paths
_yade_loop._FEW = FEW
O.reset()
host, rows_c, _ = build()
states_c = [snapshot(host, rows_c)]
for k in range(n_steps):
    host.run(1)
    if O.iter % every == 0:
        states_c.append(snapshot(host, rows_c))
result["states_single"] = states_c

# ---- D: a grain's velocity set from the script between two runs is taken up by the next run
O.reset()
host, rows_d, _ = build()
host.run(10)
g = host.ids[rows_d[2]]
O.bodies[g].state.vel = yade.Vector3(0.0, 0.0, 1.5)
host.run(1)
result["kicked_vel_after"] = list(O.bodies[g].state.vel)
result["kicked_dt"] = O.dt

# ---- E: YADE's bodies written every 7 steps only
O.reset()
host, rows_e, wrows_a = build(mirror_every=7)
result["states_mirror7"], result["yade_mirror7"] = run_chunks(host, rows_e)

# ---- F: the standalone engine, in this process
from idem_yade.mechanics.integrator import Engine  # noqa: E402

_, scene = kicked_three_particle()
engine = Engine(scene)
rows_f = [list(engine.ids).index(s) for s in sorted(scene.bodies)]
states_f = []
for k in range(0, n_steps + 1, every):
    if k:
        engine.step(every)
    states_f.append(dict(iter=k, pos=engine.pos[rows_f].tolist(), quat=engine.quat[rows_f].tolist(),
                         vel=engine.vel[rows_f].tolist(), angvel=engine.angvel[rows_f].tolist()))
result["states_standalone"] = states_f

_common.write(result)

# ---- G: bad options, each a clear error
errors = {}
for name, make in (("motion", lambda: YadeHost(motion="verlet")),
                   ("mirror_every", lambda: YadeHost(motion="engine", mirror_every=0)),
                   ("mirror_newton", lambda: YadeHost(mirror_every=3)),
                   ("collider", lambda: YadeHost(motion="engine").install(collider=True))):
    O.reset()
    try:
        make()
        errors[name] = None
    except ValueError as exc:
        errors[name] = str(exc)
result["errors"] = errors
_common.write(result)
