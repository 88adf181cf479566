"""The trapped grain of tests/test_fines.py comminuted into fine bodies in YADE (issue 21, item 3).

``fines="bodies"``: the comminuted grain's ``replace`` gives YADE bodies for
its chips; they must be in ``O.bodies`` with the chips' masses, flagged in the host's meta,
and the mass in bodies must stay the initial mass at every output row.

Run: yade -n -x tests/yade_cases/case_fine_bodies.py OUT.json OUT_DIR N_STEPS
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402

from yade import O  # noqa: E402

from idem_yade import runner as sim_mod  # noqa: E402
from idem_yade.breakage import fines as fn  # noqa: E402
from idem_yade.hosts.yade_host import YadeSimHost  # noqa: E402
from idem_yade.results.output import Recorder  # noqa: E402

from _scenes import trapped_setup  # noqa: E402

out_dir, n_steps = sys.argv[2], int(sys.argv[3])
setup = trapped_setup(fines="bodies")
sim_host = YadeSimHost(setup.build(), shape="none")
with Recorder(out_dir, params=sim_mod.run_params(setup, "yade"), h5_every=setup.output_every, vtk_every=None) as rec:
    sim = sim_mod.Simulation(sim_host, n_steps, config=sim_mod.breakage_config(setup), check_every=setup.check_every,
                             output_every=setup.output_every, recorder=rec)
    sim.run()
views = sim_host.bodies()
result = dict(
    iter=O.iter,
    events=[dict(step=e.step, mechanism=e.mechanism, fragments=list(e.fragments), fine_bodies=list(e.fine_bodies),
                 fines_mass=e.fines_mass) for e in sim.events],
    yade_mass={str(v.id): O.bodies[v.id].state.mass for v in views if O.bodies[v.id] is not None},
    fine={str(v.id): fn.is_fine(v.meta) for v in views},
    particle_mass={str(v.id): v.particle.mass for v in views},
    initial_mass=sim.initial_mass, fines_record=sim.fines.mass,
)
_common.write(result)
