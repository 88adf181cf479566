"""A grain below the minimum fragment, trapped between the plates above its strength, comminuted in YADE.

The trapped-grain set-up of tests/test_fines.py, hosted by YADE through
:class:`idem_yade.runner.Simulation` with a Recorder: the grain must be erased from
``O.bodies`` (``replace`` with no fragment), its mass go to the fines, and the work sums
of the host match the standalone engine's.

Part B: the kicked three-particle scene (no breakage) for ``N_WORK`` steps: the host's
work sums (damping, gravity, walls), to compare with the standalone engine's. Part C: the
same scene through :class:`YadeSimHost`, 200 steps: its kinetic energy from the bulk
states and from the body views.

Run: yade -n -x tests/yade_cases/case_fines.py OUT.json OUT_DIR N_STEPS N_WORK
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402

from yade import O  # noqa: E402

from idem_yade import runner as sim_mod  # noqa: E402
from idem_yade.hosts.yade_host import YadeSimHost  # noqa: E402
from idem_yade.results.output import Recorder  # noqa: E402

from _scenes import kicked_three_particle, trapped_setup  # noqa: E402
from idem_yade.hosts.base import views_kinetic_energy  # noqa: E402
from idem_yade.hosts.yade_host import YadeHost  # noqa: E402

out_dir, n_steps, n_work = sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
setup = trapped_setup()
sim_host = YadeSimHost(setup.build(), shape="none")
grain_ids = list(sim_host.host.ids)
with Recorder(out_dir, params=sim_mod.run_params(setup, "yade"), h5_every=setup.output_every, vtk_every=None) as rec:
    sim = sim_mod.Simulation(sim_host, n_steps, config=sim_mod.breakage_config(setup), check_every=setup.check_every,
                             output_every=setup.output_every, recorder=rec)
    sim.run()
result = dict(
    iter=O.iter,
    events=[dict(step=e.step, parent=e.parent, mechanism=e.mechanism, fragments=list(e.fragments),
                 fines_mass=e.fines_mass, limit=e.min_fragment_limit) for e in sim.events],
    grain_ids=grain_ids, erased=[O.bodies[i] is None for i in grain_ids], host_ids=list(sim_host.host.ids),
    model_ids=[int(i) for i in sim_host.host.model.ids], fines_mass=sim.fines.mass,
    fines_momentum=sim.fines.momentum.tolist(), energy=sim_host.energy(), initial_mass=sim.initial_mass,
)

# ---- B: work sums on a scene whose trajectory YADE and the standalone engine share
O.reset()
_, scene = kicked_three_particle()
host, _ = YadeHost.from_scene(scene, shape="none")
host.install()
host.run(n_work)
result["work_iter"] = O.iter
result["work"] = host.work.tolist()

# ---- C: the host's kinetic energy from one bulk read of the states, against the body views'
O.reset()
_, scene = kicked_three_particle()
sim_host = YadeSimHost(scene, shape="none")
sim_host.advance(200, want_details=False)
result["kinetic_arrays"] = sim_host.kinetic_energy()
result["kinetic_views"] = views_kinetic_energy(sim_host.bodies())
_common.write(result)
