"""The criterion watch in YADE (issue 28): a 12-voxel sphere between plates at 2 m/s, σ_B = 45 MPa, through
:class:`YadeSimHost` with ``motion="newton"`` and ``"engine"`` and through the standalone host, checks every
1,000 steps: each run's first breakage (step, σ_T) and the plates' forces at it.

Run: yade -n -x tests/yade_cases/case_watch.py OUT.json
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402

from yade import O  # noqa: E402

from idem_yade import runner as sim_mod  # noqa: E402
from idem_yade.experiments.setups import SingleSphereSetup  # noqa: E402
from idem_yade.hosts.standalone import StandaloneHost  # noqa: E402
from idem_yade.hosts.yade_host import YadeSimHost  # noqa: E402

setup = SingleSphereSetup(grain_voxels=12, strength=45e6)


def run(host):
    sim = sim_mod.Simulation(host, 10**9, config=sim_mod.breakage_config(setup), check_every=1000,
                             output_every=10**9)
    seen = {}
    check = sim.check_breakage

    def check_and_read():
        ids, pos, normal, vel, force = host.wall_state()
        events = check()
        if events and not seen:
            seen["load"] = 0.5 * float(sum(-force[k] @ normal[k] for k in range(2)))
        return events

    sim.check_breakage = check_and_read
    while not sim.events and host.step < 20000:
        sim.run_for(1000)
    ev = sim.events[0]
    # the grain's own σ_B: 45 MPa at d_0, a little off it at the voxel sphere's size (size hardening)
    (body,) = setup.build().bodies.values()
    return dict(step=int(ev.step), sigma_T=float(ev.sigma_T), load=seen["load"], strength=float(body.meta["strength"]))


result = {}
for motion in ("newton", "engine"):
    O.reset()
    result[motion] = run(YadeSimHost(setup.build(), shape="none", motion=motion))
result["standalone"] = run(StandaloneHost(setup.build()))
_common.write(result)
