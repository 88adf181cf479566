"""Breakage with ``motion="engine"``: the three-particle run through :class:`YadeSimHost` and through the
standalone host, in this one process, with the same breakage configuration.

16-voxel grains, σ_B = 20 MPa, the top wall at 5 m/s, checks every 100 steps: the first
grain breaks after about 500 steps (the grains start at rest, touching), and breaks
again; every breakage happens at the step its criterion is met (the criterion watch, issue 28). Each run's events (step, parent, mechanism,
fragments' masses) and its final grains' states are written, and YADE's own bodies.

Run: yade -n -x tests/yade_cases/case_motion_breakage.py OUT.json [n_steps]
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402

from yade import O  # noqa: E402

from idem_yade import runner as sim_mod  # noqa: E402
from idem_yade.experiments.setups import ThreeParticleSetup  # noqa: E402
from idem_yade.hosts.standalone import StandaloneHost  # noqa: E402
from idem_yade.hosts.yade_host import YadeSimHost  # noqa: E402

n_steps = int(sys.argv[2]) if len(sys.argv) > 2 else 6500
setup = ThreeParticleSetup(grain_voxels=16, strength=20e6, top_velocity=5.0, check_every=100, output_every=500)


def run(host):
    sim = sim_mod.Simulation(host, n_steps, config=sim_mod.breakage_config(setup), check_every=setup.check_every,
                             output_every=setup.output_every)
    sim.run()
    views = sorted(host.bodies(), key=lambda v: v.id)
    return dict(events=[dict(step=e.step, parent=e.parent, mechanism=e.mechanism,
                             masses=[float(m) for m in e.masses]) for e in sim.events],
                ids=[v.id for v in views], pos=[v.pos.tolist() for v in views], quat=[v.quat.tolist() for v in views],
                vel=[v.vel.tolist() for v in views], angvel=[v.angvel.tolist() for v in views],
                step=int(host.step), kinetic_energy=host.kinetic_energy())


result = dict(engine=run(YadeSimHost(setup.build(), shape="none", motion="engine")))
result["yade_pos"] = [list(O.bodies[i].state.pos) for i in result["engine"]["ids"]]
result["yade_angmom"] = [list(O.bodies[i].state.angMom) for i in result["engine"]["ids"]]
result["standalone"] = run(StandaloneHost(setup.build()))
_common.write(result)
