"""µs per step of the standalone engine with the criterion watch (issue 28) off and on, and against another checkout.

Run from the repository root::

    /usr/bin/python3 benchmarks/bench_watch.py [--before /path/to/other/checkout] [--steps 200] [--repeat 15]

The watch (:meth:`idem_yade.mechanics.contact.ContactModel.watch`) makes each contact
step sum every body's first moment of its node forces, evaluate σ_T/σ_B of the watched
bodies and keep the step's node records; with the watch off the kernel does none of it
(the cost of a step before the watch existed). Timed on two scenes, loaded first until
both plates carry 5 N: the three grains between plates (``ThreeParticleSetup``, 24
voxels, seated) and a pack of 27 graded grains in the oedometer's box
(``OedometerSetup``, 10 voxels, packed once and kept in ``--pack-file``), the strengths
100 times the set-ups' so that nothing reaches its criterion; the top wall then stands
still, so that each variant steps the same loaded contacts.

Strategy: chunks of ``--steps`` steps alternate between the variants in one process (the
same machine load for each), in a order reversed every other round (A B C, C B A, ...)
so that none always runs first; each round gives each variant's ratio to "off" of that
round. Reported: the median µs per step, the median of the rounds' ratios and its
interquartile range (the spread a loaded machine gives). ``--before DIR``: also time the
engine of another checkout (its ``idem_yade`` package, copied under another name into a
temporary directory so that both load in one process), e.g. the main branch, whose
kernel sums the first moments at every step; its engine gets this checkout's states
(positions, orientations, velocities, walls) after the preload, so that both step the
same contacts.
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

#: The 27-grain pack (tests/test_oedometer.py's graded pack), loaded at 2 m/s.
PACK = dict(n_grains=27, grain_voxels=10, uniformity=1.15, porosity=0.45, packing_friction=0.3,
            porosity_tolerance=0.05, top_velocity=2.0)


def _package(path):
    """The ``idem_yade`` package of the checkout at ``path``, imported as ``idem_before``."""
    tmp = tempfile.mkdtemp(prefix="bench_watch_")
    shutil.copytree(os.path.join(path, "idem_yade"), os.path.join(tmp, "idem_before"))
    sys.path.insert(0, tmp)
    return importlib.import_module("idem_before")


def _engine(pkg, kind, preload, pack_file):
    setups = importlib.import_module(pkg.__name__ + ".experiments.setups")
    standalone = importlib.import_module(pkg.__name__ + ".hosts.standalone")
    if kind == "three":
        setup = setups.ThreeParticleSetup(grain_voxels=24)
        scene = setup.build()
    else:
        oedometer = importlib.import_module(pkg.__name__ + ".experiments.oedometer")
        setup = oedometer.OedometerSetup(**PACK, pack_file=pack_file)
        scene = setup.build()
        scene.walls[scene.top_wall].velocity[:] = (0.0, 0.0, -setup.top_velocity)
    host = standalone.StandaloneHost(scene, allow_overlap=True, overlap_tolerance=float("inf"))
    eng = host.engine
    rows = [int((eng.wall_ids == w).nonzero()[0][0]) for w in (host.top_wall, host.bottom_wall)]
    for _ in range(100):  # loaded: both plates carry 5 N (a checkout whose grains start apart takes longer)
        eng.step(preload // 10)
        if all(abs(eng.wall_force[r, 2]) > 5.0 for r in rows):
            break
    # then the top wall stands still: every variant steps the same loaded contacts, however many steps
    # each has run (with the wall moving, a variant run twice as often would time a stack compressed further)
    eng.set_wall_velocity(host.top_wall, (0.0, 0.0, 0.0))
    strengths = {b.id: 100.0 * float(b.meta.get("strength", setup.strength)) for b in host.bodies()}
    return host.engine, strengths


def _quartiles(x):
    q = statistics.quantiles(x, n=4) if len(x) >= 2 else [x[0]] * 3
    return q[0], q[2]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default=None, help="another checkout to time against (e.g. the main branch)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--preload", type=int, default=1000)
    ap.add_argument("--pack-file", default=os.path.join(tempfile.gettempdir(), "bench_watch_pack27.h5"),
                    help="where the 27-grain pack is kept (packed on the first run)")
    ap.add_argument("--scenes", default="three,pack", help="comma-separated: three, pack")
    args = ap.parse_args(argv)
    import idem_yade

    before = _package(args.before) if args.before else None
    print(f"load average {os.getloadavg()[0]:.2f}; chunks of {args.steps} steps, {args.repeat} rounds, alternating")
    for kind in args.scenes.split(","):
        eng, strengths = _engine(idem_yade, kind, args.preload, args.pack_file)
        variants = {"off": lambda: eng.step(args.steps),
                    "on": lambda: eng.step(args.steps, strengths=strengths)}
        if before is not None:
            old, _ = _engine(before, kind, 10, args.pack_file)
            # the same state as this checkout's engine (its set-ups may place the grains otherwise)
            for name in ("pos", "quat", "vel", "angvel", "angmom", "wall_pos", "wall_vel"):
                getattr(old, name)[...] = getattr(eng, name)
            variants["before"] = lambda: old.step(args.steps)
        for fn in variants.values():  # warm-up (numba compiles on first use)
            fn()
        times = {k: [] for k in variants}
        ratios = {k: [] for k in variants}
        order = list(variants)
        for r in range(args.repeat):
            chunk = {}
            for k in (order if r % 2 == 0 else order[::-1]):
                t = time.perf_counter()
                variants[k]()
                chunk[k] = (time.perf_counter() - t) / args.steps * 1e6
                times[k].append(chunk[k])
            for k in variants:
                ratios[k].append(chunk[k] / chunk["off"])
        n = eng.model.n_nodes if hasattr(eng.model, "n_nodes") else ""
        print(f"{kind}: {len(eng.ids)} grains, {n} nodes, {eng.last_contacts.n_pairs if eng.last_contacts else '?'} "
              "pairs")
        for k in variants:
            lo, hi = _quartiles(ratios[k])
            print(f"  {k:>7}: median {statistics.median(times[k]):8.1f} µs/step   ratio to off: median "
                  f"{statistics.median(ratios[k]):.3f} (interquartile {lo:.3f}–{hi:.3f})")
        if eng.crossing is not None:
            print("  (a watched grain reached its criterion: the timing is not of plain steps)")


if __name__ == "__main__":
    main()
