"""µs per step of the standalone engine with the criterion watch (issue 28) off and on, and against another checkout.

Run from the repository root::

    /usr/bin/python3 benchmarks/bench_watch.py [--before /path/to/other/checkout] [--steps 200] [--repeat 7]

The watch (:meth:`idem_yade.mechanics.contact.ContactModel.watch`) makes each contact
step sum every body's first moment of its node forces (always, in the kernel), evaluate
σ_T/σ_B of the watched bodies and keep the step's node records (only when watching).
Timed on two scenes, loaded first until both plates carry 5 N: the three grains between
plates at 24 voxels (``ThreeParticleSetup``) and one 48-voxel sphere between plates
(``SingleSphereSetup``), the strengths 100 times the set-ups'
so that nothing reaches its criterion. Chunks of ``--steps`` steps alternate between
the variants in one process (the same machine load for each); the median and the best
chunk are reported, and the ratios to "off" (on a loaded machine the best is the
steadier).

``--before DIR``: also time the engine of another checkout (its ``idem_yade`` package,
copied under another name into a temporary directory so that both load in one process),
e.g. the main branch before the watch; its engine gets this checkout's states (positions,
orientations, velocities, walls) after the preload, so that both step the same contacts.
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import statistics
import sys
import tempfile
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)


def _package(path):
    """The ``idem_yade`` package of the checkout at ``path``, imported as ``idem_before``."""
    tmp = tempfile.mkdtemp(prefix="bench_watch_")
    shutil.copytree(os.path.join(path, "idem_yade"), os.path.join(tmp, "idem_before"))
    sys.path.insert(0, tmp)
    return importlib.import_module("idem_before")


def _engine(pkg, kind, preload):
    setups = importlib.import_module(pkg.__name__ + ".experiments.setups")
    standalone = importlib.import_module(pkg.__name__ + ".hosts.standalone")
    setup = (setups.ThreeParticleSetup(grain_voxels=24) if kind == "three" else
             setups.SingleSphereSetup(grain_voxels=48))
    host = standalone.StandaloneHost(setup.build())
    eng = host.engine
    rows = [int((eng.wall_ids == w).nonzero()[0][0]) for w in (host.top_wall, host.bottom_wall)]
    for _ in range(100):  # loaded: both plates carry 5 N (a checkout whose grains start apart takes longer)
        eng.step(preload // 10)
        if all(abs(eng.wall_force[r, 2]) > 5.0 for r in rows):
            break
    strengths = {b.id: 100.0 * setup.strength for b in host.bodies()}
    return host.engine, strengths


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default=None, help="another checkout to time against (e.g. the main branch)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--preload", type=int, default=1000)
    args = ap.parse_args(argv)
    import idem_yade

    before = _package(args.before) if args.before else None
    print(f"load average {os.getloadavg()[0]:.2f}; chunks of {args.steps} steps, {args.repeat} each, alternating")
    for kind in ("three", "sphere"):
        eng, strengths = _engine(idem_yade, kind, args.preload)
        variants = {"off": lambda: eng.step(args.steps),
                    "on": lambda: eng.step(args.steps, strengths=strengths)}
        if before is not None:
            old, _ = _engine(before, kind, 10)
            # the same state as this checkout's engine (its set-ups may place the grains otherwise)
            for name in ("pos", "quat", "vel", "angvel", "angmom", "wall_pos", "wall_vel"):
                getattr(old, name)[...] = getattr(eng, name)
            variants["before"] = lambda: old.step(args.steps)
        for fn in variants.values():  # warm-up (numba compiles on first use)
            fn()
        times = {k: [] for k in variants}
        ratios = {k: [] for k in variants}
        for _ in range(args.repeat):
            chunk = {}
            for k, fn in variants.items():
                t = time.perf_counter()
                fn()
                chunk[k] = (time.perf_counter() - t) / args.steps * 1e6
                times[k].append(chunk[k])
            for k in variants:
                ratios[k].append(chunk[k] / chunk["off"])
        n = eng.model.n_nodes if hasattr(eng.model, "n_nodes") else ""
        print(f"{kind}: {len(eng.ids)} grains, {n} nodes")
        for k in variants:
            print(f"  {k:>7}: median {statistics.median(times[k]):8.1f} µs/step, best {min(times[k]):8.1f}   "
                  f"ratio to off: median {statistics.median(ratios[k]):.3f}, of the bests {min(times[k]) / min(times['off']):.3f}")
        if eng.crossing is not None:
            print("  (a watched grain reached its criterion: the timing is not of plain steps)")


if __name__ == "__main__":
    main()
