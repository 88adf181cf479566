"""The cost of BLAS on one thread (issue 29): µs per step, per breakage check and per grain built, BLAS on 1 or 2 threads.

Run from the repository root::

    /usr/bin/python3 benchmarks/bench_blas_threads.py [--steps 100] [--repeat 5] [--numba 1 2]

idem_yade runs BLAS on one thread (:mod:`idem_yade._blas`) so that its results do not
depend on the CPU count; before, OpenBLAS ran one thread per CPU. This times both in one
process, in chunks alternating BLAS 1 ("after") and 2 ("before") threads, for each numba
thread count, on the tests' 27-grain oedometer pack (``tests/test_oedometer.py``,
``GRADED``: ~90 nodes a grain), with the top wall moving in at 2 m/s:

- **step**: ``host.advance(steps)`` of the standalone engine;
- **check**: ``Simulation.check_breakage`` where nothing breaks (every grain's stress
  tensor and principal stresses: the ``eigvalsh`` whose last bits followed BLAS's threads);
- **grain**: ``ImageParticle.from_mask`` of a 20-voxel sphere (its principal frame,
  ``eigh``, and inertia, ``r.T @ r``: what each fragment of a breakage goes through).

Medians of the chunks; the ratio after / before. The load average is printed: the machine
may be shared.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.abspath(os.path.join(HERE, ".."))
for p in (ROOT, os.path.join(ROOT, "tests")):
    if p not in sys.path:
        sys.path.insert(0, p)

import numpy as np  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100, help="steps per timed chunk")
    ap.add_argument("--repeat", type=int, default=5, help="chunks per setting")
    ap.add_argument("--numba", type=int, nargs="+", default=[1, 2], help="numba thread counts")
    args = ap.parse_args(argv)

    import numba

    from idem_yade import _blas
    from idem_yade.experiments import OedometerSetup
    from idem_yade.hosts.standalone import StandaloneHost
    from idem_yade.particles import sphere
    from idem_yade.particles.particle import ImageParticle
    from idem_yade.runner import Simulation, breakage_config
    from test_oedometer import GRADED

    ctl = _blas._get_controller()
    setup = OedometerSetup(**GRADED)
    host = StandaloneHost(setup.build())
    host.set_wall_velocity(host.top_wall, (0.0, 0.0, -2.0))
    sim = Simulation(host, 0, config=breakage_config(setup, strength=1e12))
    for v in host.bodies():
        v.meta["strength"] = 1e12  # (each grain's own strength, the host's meta dict): nothing breaks
    mask = sphere(20)

    def step():
        t0 = time.perf_counter()
        host.advance(args.steps, want_details=False)
        return (time.perf_counter() - t0) / args.steps

    def check():
        host.advance(1, want_details=True)
        t0 = time.perf_counter()
        assert not sim.check_breakage()
        return time.perf_counter() - t0

    def grain():
        t0 = time.perf_counter()
        ImageParticle.from_mask(mask, voxel_size=1e-5, density=2650.0)
        return time.perf_counter() - t0

    measures = dict(step=step, check=check, grain=grain)
    res = {}
    for nt in args.numba:
        numba.set_num_threads(nt)
        for name, fn in measures.items():  # warm-up (compilation, caches)
            fn()
        times = {(name, b): [] for name in measures for b in (1, 2)}
        for _ in range(args.repeat):
            for b in (1, 2):
                with ctl.limit(limits=b, user_api="blas"):
                    for name, fn in measures.items():
                        times[name, b].append(fn())
        for name in measures:
            after, before = (float(np.median(times[name, b])) for b in (1, 2))
            res[f"{name} numba {nt}"] = dict(blas1_us=after * 1e6, blas2_us=before * 1e6, ratio=after / before)
    print(json.dumps(dict(load=os.getloadavg()[0], steps=args.steps, repeat=args.repeat, results=res), indent=1))
    print(f"{'measure':<22}{'BLAS 2 (before), µs':>22}{'BLAS 1 (after), µs':>22}{'after/before':>14}")
    for k, v in res.items():
        print(f"{k:<22}{v['blas2_us']:>22.1f}{v['blas1_us']:>22.1f}{v['ratio']:>14.3f}")


if __name__ == "__main__":
    main()
