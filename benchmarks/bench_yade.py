"""µs per step of the three-particle scene, YADE-hosted vs standalone: same scene, same machine, one run.

Run from the repository root (it re-launches itself under ``yade -n -x`` when started
by a plain Python)::

    yade -n -x benchmarks/bench_yade.py [--steps N] [--repeat R] [--grain-voxels G]
    /usr/bin/python3 benchmarks/bench_yade.py [...]

The scene is the paper's three-particle set-up (idem_yade.experiments.setups, Table 1
parameters, dt = 1 ns, 48 voxels across a grain by default) brought into load: the
standalone engine first runs it (top wall at 2 m/s) until the top and bottom walls
both carry more than 5 N, then both engines start from that same state. The engines
run alternately, ``--steps`` steps at a time, ``--repeat`` times each, so they go
through the same states (their trajectories agree, tests/test_yade_host.py) under the
same machine load; the best time of each is shown, with the YADE step split into its
parts. Target (issue 5): YADE-hosted ≤ 1.3 × standalone.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(sys.argv[0] if sys.argv and sys.argv[0].endswith(".py") else __file__))
ROOT = os.path.abspath(os.path.join(HERE, ".."))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

try:
    import yade  # noqa: F401
except ImportError:  # a plain Python: run this file under yade
    exe = shutil.which("yade")
    if exe is None:
        raise SystemExit("bench_yade.py needs the yade executable (Debian package 'yade')")
    raise SystemExit(subprocess.call([exe, "-n", "-x", os.path.join(HERE, "bench_yade.py"), *sys.argv[1:]], cwd=ROOT))

import numpy as np  # noqa: E402
from yade import O  # noqa: E402

from idem_yade.experiments.setups import ThreeParticleSetup  # noqa: E402
from idem_yade.mechanics.integrator import Engine  # noqa: E402
from idem_yade.hosts.yade_host import YadeHost  # noqa: E402


def main(argv):
    ap = argparse.ArgumentParser(prog="bench_yade.py", description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="steps per timed chunk")
    ap.add_argument("--repeat", type=int, default=10, help="chunks per engine")
    ap.add_argument("--grain-voxels", type=int, default=48, help="voxels across a grain")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    setup = ThreeParticleSetup(grain_voxels=args.grain_voxels, breakage=False)
    scene = setup.build()
    t_scene = time.perf_counter() - t0
    nodes = [b.particle.n_nodes for b in scene.bodies.values()]
    engine = Engine(scene, allow_large_dt=True)
    t0 = time.perf_counter()
    host, ids = YadeHost.from_scene(scene)
    t_bodies = time.perf_counter() - t0
    host.install()
    warm = 200
    engine.step(warm)  # compile, caches
    host.run(warm)

    n = args.steps
    t_sa, t_host, contact_nodes = [], [], []
    for _ in range(args.repeat):
        t = time.perf_counter()
        engine.step(n)
        t_sa.append((time.perf_counter() - t) / n)
        t = time.perf_counter()
        host.run(n)
        t_host.append((time.perf_counter() - t) / n)
        contact_nodes.append(host.last.n_contact_nodes)
    # one more chunk each: the YADE step split into its parts, and O.run with our PyRunner
    host.reset_timings()
    host.timing = True
    host.run(n)
    host.timing = False
    tm = host.timings()
    split = np.array([tm.read, tm.contact, tm.write]) / tm.steps
    t = time.perf_counter()
    O.run(n // 2, True)
    t1 = time.perf_counter() - t
    t = time.perf_counter()
    O.run(n // 2 + 2 * n, True)
    t_orun = (time.perf_counter() - t - t1) / (2 * n)  # slope: O.run's fixed cost on return cancels
    t = time.perf_counter()
    engine.step(n + n // 2 + n // 2 + 2 * n)
    t_sa_tail = (time.perf_counter() - t) / (4 * n)
    engine.sync()
    pos_y = host.states()[0][[host.ids.index(ids[s]) for s in sorted(scene.bodies)]]
    pos_s = np.array([scene.bodies[s].pos for s in sorted(scene.bodies)])

    us = 1e6
    sa, yh = np.array(t_sa), np.array(t_host)
    ratio = yh.sum() / sa.sum()
    steps = warm + args.repeat * n
    print()
    print(f"three-particle scene: {args.grain_voxels} voxels across a grain (h = {setup.diameter / args.grain_voxels * 1e6:.1f} µm), "
          f"nodes {nodes}, 6 walls, dt = {setup.dt:g} s, top wall {setup.top_velocity:g} m/s")
    print(f"run: steps {warm:,}..{steps:,} of the loading, {args.repeat} alternating chunks of {n:,} steps per engine; "
          f"penetrating nodes at the chunk ends {contact_nodes}")
    print(f"scene built in {t_scene:.1f} s; YADE bodies with LevelSet shapes in {t_bodies:.2f} s")
    print(f"per chunk, µs/step: standalone {' '.join(f'{t * us:.0f}' for t in sa)}; YADE {' '.join(f'{t * us:.0f}' for t in yh)}")
    print()
    print(f"{'engine':<56}{'µs/step':>10}{'× standalone':>15}")
    print("-" * 81)
    print(f"{'standalone (Engine.step)':<56}{sa.mean() * us:>10.1f}{1.0:>15.2f}")
    print(f"{'YADE, host.run (Python loop around O.step)':<56}{yh.mean() * us:>10.1f}{ratio:>15.2f}")
    print(f"{'YADE, O.run (PyRunner in O.engines; vs standalone after)':<56}{t_orun * us:>10.1f}{t_orun / t_sa_tail:>15.2f}")
    print(f"{'  host.run split: read states from YADE':<56}{split[0] * us:>10.1f}")
    print(f"{'  host.run split: contact kernel':<56}{split[1] * us:>10.1f}")
    print(f"{'  host.run split: write forces (setPermF/T)':<56}{split[2] * us:>10.1f}")
    print(f"{'  host.run split: rest (O.step: NewtonIntegrator; loop)':<56}{(tm_total(tm, n) - split.sum()) * us:>10.1f}")
    print()
    print(f"target YADE-hosted <= 1.3 x standalone: {'met' if ratio <= 1.3 else 'NOT met'} ({ratio:.2f} x, "
          f"ratio of the summed chunk times; median of the per-chunk ratios {np.median(yh / sa):.2f} x). "
          f"Positions of the two engines at the end differ by {np.abs(pos_y - pos_s).max() / setup.diameter:.1e} "
          f"of the grain diameter.")


def tm_total(tm, n):
    return tm.total / tm.steps


main(sys.argv[1:])
