"""Compile every numba kernel once, on a tiny scene, into numba's on-disk cache (``python3 -m idem_yade warm-up``).

Contract: :func:`warm_up` runs what a run runs — grains built from masks (the field
kernels), the contact kernel (serial and threaded) and the integrator, a breakage check
that breaks a grain (the fracture kernels) and the YADE host's step work — on three
16-voxel grains weak enough to break in the first microseconds. Every kernel is
``cache=True``: numba writes it to ``__pycache__`` beside its source, so the next process
(a run in the standalone engine or in YADE) loads it instead of compiling it (about a
minute). ``tools/setup.sh`` calls it; when the cache is full it takes a few seconds.
"""

from __future__ import annotations

import logging
import time

import numpy as np

__all__ = ["warm_up"]

log = logging.getLogger(__name__)


def warm_up():
    """Compile (or load from the cache) every numba kernel of the package; returns the wall time, s."""
    import numba

    from ..experiments.setups import ThreeParticleSetup
    from ..hosts.standalone import StandaloneHost
    from ..mechanics.integrator import step_work
    from .loop import Simulation, breakage_config

    t0 = time.perf_counter()
    # three small grains, weak enough that one breaks within the first 3,000 steps (of 5 ns, below
    # the whole grains' stable step)
    setup = ThreeParticleSetup(grain_voxels=16, strength=2.0e6, top_velocity=10.0, dt=5e-9)
    host = StandaloneHost(setup.build())
    sim = Simulation(host, 0, config=breakage_config(setup), check_interval=5e-8, output_interval=1e-6,
                     end_time=15e-6)
    quiet = logging.getLogger("idem_yade.runner.loop")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # (the voxel floor of 16-voxel grains binds: not news here)
    try:
        sim.run()
    finally:
        quiet.setLevel(level)
    if not sim.events:
        log.warning("warm-up: no grain broke; the fracture kernels compile at a run's first breakage")
    # the threaded contact kernel (many pairs)
    if numba.get_num_threads() > 1:
        host.model.parallel_pairs = 0
        host.advance(2, want_details=True)
    # the YADE host's step work (motion="newton"): the same array types it passes
    n = 2
    z = np.zeros((n, 3))
    step_work(z, z.copy(), z.copy(), z.copy(), np.ones(n), np.zeros(3), 0.5, 1e-9, np.zeros((1, 3)),
              np.zeros((1, 3)), np.zeros(3))
    return time.perf_counter() - t0
