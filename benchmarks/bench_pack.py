"""µs per step of packs of ~400-node grains (125, 1,000, 4,000): standalone and YADE-hosted, 1 and 2 threads, YADE's native level-set DEM, and the cost of breakage.

Run from the repository root::

    /usr/bin/python3 benchmarks/bench_pack.py [--sizes 125 1000 4000] [--steps 60] [--repeat 3]
                                              [--native-max 1000] [--no-yade] [--threads 1 2]

The packs: one 125-grain oedometer sample (``OedometerSetup``: a log-normal grading of
d50 = 0.75 mm, C_u = 1.3, 20 voxels across d50, nodes every 75 µm — about 370 nodes a
grain — packed by radius expansion to porosity 0.42; kept in ``out/bench_pack/``), tiled
side by side into 1,000 (2 × 2 × 2) and 4,000 (4 × 4 × 2) grains in one box, a voxel
apart where their walls were (no overlap). Each step is a loading step: the top
wall moves down at 0.5 m/s, dt = 1 ns, Table 1 contacts (per area).

- **standalone**: :class:`idem_yade.mechanics.integrator.Engine`; **YADE-hosted**:
  :class:`idem_yade.hosts.yade_host.YadeHost` (``host.run``, grains without shapes), in
  its three ways: ``motion="newton"`` (YADE's NewtonIntegrator moves the grains from the
  forces the host writes), ``motion="engine"`` (our integrator moves them; their states
  go into YADE every step while the next contact kernel runs) and the same with
  ``mirror_every=`` :data:`MIRROR_EVERY` (the states go into YADE every that many
  steps); all timed in chunks of ``--steps`` steps alternating 1 and 2 threads
  (``numba.set_num_threads``) in one process, so the threads see the same machine load;
  the median chunk is reported.
- **YADE native**: YADE's own level-set contact on the same grains (``LevelSet`` shapes
  with our surface nodes, ``Ig2_LevelSet_LevelSet_ScGeom``, ``Ig2_Wall_LevelSet_ScGeom``,
  ``Law2_ScGeom_FrictPhys_CundallStrack``, ``InsertionSortCollider``, YADE run with
  ``-j1``), timed as the slope of ``O.run`` (its fixed cost on return cancels).
- **hosted / standalone**: both engines in the YADE process, chunks alternating, so they
  share the machine's load; the median of the per-chunk ratios, and the hosted step split
  into reading the states, the contact step, writing the forces and ``O.step()``.
- **breakage** (both engines, 1 thread): a check where nothing breaks
  (``Simulation.check_breakage``), a breakage (one loaded grain made weak; the time of
  the check that breaks it, the fragments' set-up included: their node areas, clusters
  and the pair list updated around them) and the step after it, against a normal step;
  the first breakage is a warm-up, then :data:`BREAKAGE_PAIRS` breakages are timed with a
  plain step after them and as many, alternating, with the step ``Simulation.run`` makes
  after a breakage (the released energy settled from the kernel's own sum of the elastic
  energy, so without the contact details); medians.

The machine's load average is printed: on a shared machine a 2-thread step waits for the
slower thread, so speed-ups need an idle machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(sys.argv[0] if sys.argv and sys.argv[0].endswith("bench_pack.py")
                                       else globals().get("__file__", sys.argv[0])))
ROOT = os.path.abspath(os.path.join(HERE, ".."))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

try:
    import yade  # noqa: F401

    IN_YADE = True
except ImportError:
    IN_YADE = False

OUT = os.path.join(ROOT, "out", "bench_pack")
TILES = {125: (1, 1, 1), 1000: (2, 2, 2), 4000: (4, 4, 2)}


def setup():
    from idem_yade.experiments.oedometer import OedometerSetup

    return OedometerSetup(n_grains=125, uniformity=1.3, porosity=0.42, porosity_tolerance=0.05,
                          pack_file=os.path.join(OUT, "pack125.h5"), breakage=False)


def pack(n):
    """The scene of ``n`` grains (a tiling of the 125-grain pack)."""
    from idem_yade.experiments.oedometer import load_pack

    s = setup()
    if not os.path.isfile(s.pack_file):
        os.makedirs(OUT, exist_ok=True)
        print(f"packing the 125-grain sample into {s.pack_file} (once)", flush=True)
        s.build()
    base = load_pack(s.pack_file, s)
    if n not in TILES:
        raise SystemExit(f"--sizes must be among {sorted(TILES)}, got {n}")
    kx, ky, kz = TILES[n]
    walls = base.walls
    xs = sorted(float(w.point[0]) for w in walls.values() if abs(w.normal[0]) > 0.5)
    ys = sorted(float(w.point[1]) for w in walls.values() if abs(w.normal[1]) > 0.5)
    h = float(walls[base.top_wall].point[2] - walls[base.bottom_wall].point[2])
    gap = s.voxel_size  # a voxel between tiles: a grain's smooth surface may bulge past its nodes
    lx, ly, h = xs[1] - xs[0] + gap, ys[1] - ys[0] + gap, h + gap
    scene = s.scene(s.d50)
    k = 0
    for i in range(kx):
        for j in range(ky):
            for m in range(kz):
                for b in base.bodies.values():
                    meta = dict(b.meta, original=k)
                    scene.add_body(b.particle, b.pos + np.array([i * lx, j * ly, m * h]), b.quat, meta=meta)
                    k += 1
    x0, y0 = xs[0], ys[0]
    scene.add_wall((x0, y0, 0.0), (0, 0, 1), role="bottom")
    scene.add_wall((x0, y0, kz * h), (0, 0, -1), role="top")
    scene.add_wall((x0, 0, 0), (1, 0, 0))
    scene.add_wall((x0 + kx * lx, 0, 0), (-1, 0, 0))
    scene.add_wall((0, y0, 0), (0, 1, 0))
    scene.add_wall((0, y0 + ky * ly, 0), (0, -1, 0))
    scene.dt_mode = "fixed"
    return scene


def load_average():
    try:
        return os.getloadavg()[0]
    except OSError:
        return math.nan


def alternate(step_fn, steps, repeat, threads):
    """Median seconds per step of ``step_fn(steps)`` for each thread count, chunks alternating."""
    import numba

    times = {t: [] for t in threads}
    for _ in range(repeat):
        for t in threads:
            numba.set_num_threads(t)
            t0 = time.perf_counter()
            step_fn(steps)
            times[t].append((time.perf_counter() - t0) / steps)
    numba.set_num_threads(max(threads))
    return {t: float(np.median(v)) for t, v in times.items()}


# ---------------------------------------------------------------------------------------
# standalone
# ---------------------------------------------------------------------------------------

def bench_standalone(n, steps, repeat, threads):
    from idem_yade.mechanics.integrator import Engine

    scene = pack(n)
    engine = Engine(scene)
    engine.set_wall_velocity(scene.top_wall, (0.0, 0.0, -0.5))
    nodes = sum(b.particle.n_nodes for b in scene.bodies.values()) / len(scene.bodies)
    import numba

    for t in threads:  # compile and warm up both kernels
        numba.set_num_threads(t)
        engine.step(5)
    out = alternate(engine.step, steps, repeat, threads)
    engine.step(1, want_details=True)
    res = engine.last_contacts
    return dict(n=n, nodes=nodes, pairs=int(res.n_pairs), contact_nodes=int(res.n_contact_nodes),
                per_step={str(t): v for t, v in out.items()})


def standalone_host(n):
    from idem_yade.hosts.standalone import StandaloneHost

    return StandaloneHost(pack(n))


#: The second ``mirror_every`` of the YADE host with ``motion="engine"`` (the first is 1).
MIRROR_EVERY = 10

#: Breakages timed by :func:`bench_breakage` for each of its two measures of the step after.
BREAKAGE_PAIRS = 3


def bench_breakage(n, repeat, make_host=standalone_host):
    """Seconds of a normal step, a check where nothing breaks, a breakage and the step after (1 thread).

    ``make_host(n)``: the :class:`~idem_yade.hosts.base.Host` of the ``n``-grain pack
    (standalone, or YADE's in the YADE part).
    """
    import numba

    from idem_yade.runner import Simulation, breakage_config

    numba.set_num_threads(1)
    host = make_host(n)
    host.set_wall_velocity(host.top_wall, (0.0, 0.0, -0.5))
    s = setup()
    sim = Simulation(host, 0, config=breakage_config(s, strength=1e12))
    host.advance(20, want_details=False)

    def normal():
        t0 = time.perf_counter()
        host.advance(20, want_details=False)
        return (time.perf_counter() - t0) / 20

    step = float(np.median([normal() for _ in range(repeat)]))
    checks = []
    for _ in range(repeat):
        host.advance(1, want_details=True)
        t0 = time.perf_counter()
        assert not sim.check_breakage()
        checks.append(time.perf_counter() - t0)
    out = dict(n=n, step=step, check=float(np.median(checks)))
    res_breaks = []
    # the first breakage warms up (numba caches, imports); then breakages alternate between
    # the step after it alone and that step as Simulation.run makes it (the energy the
    # replacement released settled, with the contact details only if the model does not
    # sum its elastic energy itself); medians of each
    for k in range(1 + 2 * BREAKAGE_PAIRS):
        host.advance(1, want_details=True)
        res = host.contacts()
        views = sorted(host.bodies(), key=lambda v: -res.patches(v.id).n)
        weak = views[k:k + 1]  # one grain, the k-th most loaded
        for v in weak:
            v.meta["strength"] = 1.0  # the host's own meta dict
        t0 = time.perf_counter()
        events = sim.check_breakage()
        t_break = time.perf_counter() - t0
        as_run = k > 0 and k % 2 == 0
        t0 = time.perf_counter()
        if not as_run:
            host.advance(1, want_details=False)
            sim._pending = None  # (the energy account is not followed here)
        else:
            host.advance(1, want_details=sim._pending is not None and sim.settle_needs_details())
            if sim._pending is not None:
                sim._settle_energy()
        t_after = time.perf_counter() - t0
        if k > 0:
            res_breaks.append((len(events), t_break, t_after, as_run))
        for v in weak:
            v.meta["strength"] = 1e12
    alone = [r for r in res_breaks if not r[3]]
    run = [r for r in res_breaks if r[3]]
    out.update(breaks=int(np.median([r[0] for r in alone])), breakage=float(np.median([r[1] for r in res_breaks])),
               after=float(np.median([r[2] for r in alone])), after_run=float(np.median([r[2] for r in run])),
               updates=host.model.n_updates)
    return out


# ---------------------------------------------------------------------------------------
# YADE (this file run by yade -n -x)
# ---------------------------------------------------------------------------------------

def bench_yade_hosted(n, steps, repeat, threads, motion="newton", mirror_every=1):
    """The YADE-hosted step and, in the same process, the standalone one, chunks alternating.

    ``motion``: the host's (:class:`~idem_yade.hosts.yade_host.YadeHost`): ``"newton"``
    (YADE's NewtonIntegrator moves the grains from the forces written) or ``"engine"``
    (our integrator, the states written into YADE while the next kernel runs, every
    ``mirror_every`` steps).
    Returns µs-per-step medians of both, the median of the per-chunk ratios, and the
    hosted step split into its parts (:class:`~idem_yade.hosts.yade_host.HostTimings`).
    """
    import numba
    from yade import O

    from idem_yade.hosts.yade_host import YadeHost
    from idem_yade.mechanics.integrator import Engine

    O.reset()
    scene = pack(n)
    host, ids = YadeHost.from_scene(scene, shape="none", motion=motion, mirror_every=mirror_every)
    host.install(collider=False)
    host.set_wall_velocity(ids[scene.top_wall], (0.0, 0.0, -0.5))
    sa_scene = pack(n)
    engine = Engine(sa_scene)
    engine.set_wall_velocity(sa_scene.top_wall, (0.0, 0.0, -0.5))
    for t in threads:
        numba.set_num_threads(t)
        host.run(5)
        engine.step(5)
    times = {(k, t): [] for k in ("hosted", "standalone") for t in threads}
    parts = {t: [] for t in threads}
    for _ in range(repeat):
        for t in threads:
            numba.set_num_threads(t)
            t0 = time.perf_counter()
            engine.step(steps)
            times[("standalone", t)].append((time.perf_counter() - t0) / steps)
            host.reset_timings()
            host.timing = True
            t0 = time.perf_counter()
            host.run(steps)
            times[("hosted", t)].append((time.perf_counter() - t0) / steps)
            host.timing = False
            tm = host.timings()
            parts[t].append([tm.read / tm.steps, tm.contact / tm.steps, tm.write / tm.steps,
                             (tm.total - tm.read - tm.contact - tm.write - tm.hooks) / tm.steps])
    numba.set_num_threads(max(threads))
    med = {k: float(np.median(v)) for k, v in times.items()}
    return dict(n=n, motion=motion, mirror_every=mirror_every, per_step={str(t): med[("hosted", t)] for t in threads},
                standalone={str(t): med[("standalone", t)] for t in threads},
                ratio={str(t): float(np.median(np.array(times[("hosted", t)]) / np.array(times[("standalone", t)])))
                       for t in threads},
                parts={str(t): np.median(np.array(parts[t]), axis=0).tolist() for t in threads})


def yade_sim_host(n):
    from yade import O

    from idem_yade.hosts.yade_host import YadeSimHost

    O.reset()
    return YadeSimHost(pack(n), shape="none")


def bench_yade_native(n, steps):
    import yade
    from yade import O

    from idem_yade.hosts.yade_host import level_set_shape

    O.reset()
    scene = pack(n)
    mat = O.materials.append(yade.FrictMat(young=1e8, poisson=0.3, frictionAngle=math.atan(0.4), density=2650.0))
    t0 = time.perf_counter()
    bodies = []
    shapes = {}
    for b in scene.bodies.values():
        key = id(b.particle)
        if key not in shapes:
            shapes[key] = level_set_shape(b.particle)
        body = yade.Body()
        body.shape = shapes[key]
        body.material = O.materials[mat]
        body.aspherical = True
        s = body.state
        s.mass = float(b.particle.mass)
        s.inertia = yade.Vector3(*b.particle.inertia.tolist())
        s.pos = yade.Vector3(*b.pos.tolist())
        s.ori = yade.Quaternion(*b.quat.tolist())
        bodies.append(body)
    O.bodies.append(bodies)
    for w in scene.walls.values():
        axis = int(np.argmax(np.abs(w.normal)))
        sense = 1 if w.normal[axis] > 0 else -1
        wid = O.bodies.append(yade.utils.wall(float(w.point[axis]), axis=axis, sense=sense, material=mat))
        if w.id == scene.top_wall:
            O.bodies[wid].state.vel = yade.Vector3(0, 0, -0.5)
    t_build = time.perf_counter() - t0
    rmin = min(b.particle.bounding_radius for b in scene.bodies.values())
    O.engines = [
        yade.ForceResetter(),
        yade.InsertionSortCollider([yade.Bo1_LevelSet_Aabb(), yade.Bo1_Wall_Aabb()], verletDist=0.1 * rmin),
        yade.InteractionLoop([yade.Ig2_LevelSet_LevelSet_ScGeom(), yade.Ig2_Wall_LevelSet_ScGeom()],
                             [yade.Ip2_FrictMat_FrictMat_FrictPhys()], [yade.Law2_ScGeom_FrictPhys_CundallStrack()]),
        yade.NewtonIntegrator(damping=0.5),
    ]
    O.dt = 1e-9
    O.run(3, True)
    t0 = time.perf_counter()
    O.run(steps, True)
    t1 = time.perf_counter() - t0
    t0 = time.perf_counter()
    O.run(2 * steps, True)
    t2 = time.perf_counter() - t0
    return dict(n=n, per_step=(t2 - t1) / steps, build=t_build, interactions=len(O.interactions))


def yade_main(args):
    import numba

    rows = []
    for n in args.sizes:
        rows.append(dict(kind="hosted", **bench_yade_hosted(n, args.steps, args.repeat, args.threads)))
        print("YADEJSON " + json.dumps(rows[-1]), flush=True)
        for every in (1, MIRROR_EVERY):
            rows.append(dict(kind=f"hosted_engine{every}", **bench_yade_hosted(n, args.steps, args.repeat, args.threads,
                                                                               motion="engine", mirror_every=every)))
            print("YADEJSON " + json.dumps(rows[-1]), flush=True)
    for n in args.sizes:
        if n <= args.breakage_max:
            rows.append(dict(kind="breakage", **bench_breakage(n, args.repeat, yade_sim_host)))
            print("YADEJSON " + json.dumps(rows[-1]), flush=True)
    if not args.no_native:
        numba.set_num_threads(1)
        for n in args.sizes:
            if n <= args.native_max:
                rows.append(dict(kind="native", **bench_yade_native(n, max(3, args.native_steps))))
                print("YADEJSON " + json.dumps(rows[-1]), flush=True)


# ---------------------------------------------------------------------------------------
# the table
# ---------------------------------------------------------------------------------------

def main(args):
    print(f"load average at the start: {load_average():.2f} (2 cores)", flush=True)
    sa = {}
    for n in args.sizes:
        sa[n] = bench_standalone(n, args.steps, args.repeat, args.threads)
        print(f"standalone {n}: " + ", ".join(f"{t} thread(s) {v * 1e6:,.0f} µs/step"
                                              for t, v in sa[n]["per_step"].items())
              + f" ({sa[n]['nodes']:.0f} nodes/grain, {sa[n]['pairs']:,} pairs, {sa[n]['contact_nodes']:,} springs)",
              flush=True)
    br = {}
    for n in args.sizes:
        if n <= args.breakage_max:
            br[n] = bench_breakage(n, args.repeat)
            print(f"breakage {n}: " + json.dumps(br[n]), flush=True)
    yd = {}
    exe = shutil.which("yade")
    if not args.no_yade and exe is not None:
        cmd = [exe, "-j1", "-n", "-x", os.path.join(HERE, "bench_pack.py"), "--yade-part",
               "--sizes", *map(str, args.sizes), "--steps", str(args.steps), "--repeat", str(args.repeat),
               "--threads", *map(str, args.threads), "--native-max", str(args.native_max),
               "--native-steps", str(args.native_steps), "--breakage-max", str(args.breakage_max)] \
            + (["--no-native"] if args.no_native else [])
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        for line in proc.stdout.splitlines():
            if line.startswith("YADEJSON "):
                r = json.loads(line[len("YADEJSON "):])
                yd[(r["kind"], r["n"])] = r
        if proc.returncode != 0:
            print(proc.stdout[-3000:], proc.stderr[-3000:])
    print(f"load average at the end: {load_average():.2f}")
    us = 1e6
    print()
    # hosted / standalone: the median of the per-chunk ratios of the YADE process, where
    # both engines ran alternately (the standalone column is this process's own run)
    head = f"{'grains':>7} {'nodes':>6} {'threads':>8} {'standalone µs':>14} {'(in YADE) µs':>13} {'YADE-hosted µs':>15} " \
           f"{'hosted/sa':>10} {'engine motion µs':>17} {'hosted/sa':>10} {f'mirror /{MIRROR_EVERY} µs':>15} " \
           f"{'hosted/sa':>10} {'YADE native µs':>15} {'ours/native':>12}"
    print(head)
    print("-" * len(head))
    for n in args.sizes:
        nat = yd.get(("native", n))
        hosted = yd.get(("hosted", n), {})
        eng = yd.get(("hosted_engine1", n), {})
        eng_k = yd.get((f"hosted_engine{MIRROR_EVERY}", n), {})
        for t in args.threads:
            s = sa[n]["per_step"][str(t)]
            h = hosted.get("per_step", {}).get(str(t))
            s_in = hosted.get("standalone", {}).get(str(t), math.nan)
            ratio = hosted.get("ratio", {}).get(str(t), math.nan)
            he = eng.get("per_step", {}).get(str(t))
            ratio_e = eng.get("ratio", {}).get(str(t), math.nan)
            hk = eng_k.get("per_step", {}).get(str(t))
            ratio_k = eng_k.get("ratio", {}).get(str(t), math.nan)
            print(f"{n:>7} {sa[n]['nodes']:>6.0f} {t:>8} {s * us:>14,.0f} {s_in * us:>13,.0f} "
                  f"{(h * us if h else math.nan):>15,.0f} {ratio:>10.2f} "
                  f"{(he * us if he else math.nan):>17,.0f} {ratio_e:>10.2f} "
                  f"{(hk * us if hk else math.nan):>15,.0f} {ratio_k:>10.2f} "
                  f"{(nat['per_step'] * us if nat else math.nan):>15,.0f} "
                  f"{(min(s, h or math.inf) / nat['per_step'] if nat else math.nan):>12.3f}")
        if len(args.threads) > 1:
            t1, t2 = sa[n]["per_step"][str(args.threads[0])], sa[n]["per_step"][str(args.threads[-1])]
            print(f"{'':>7} speed-up standalone {args.threads[-1]} vs {args.threads[0]} thread(s): {t1 / t2:.2f} ×")
    print()
    for n in args.sizes:
        hosted = yd.get(("hosted", n))
        if not hosted:
            continue
        for t in args.threads:
            r, c, w, rest = (x * us for x in hosted["parts"][str(t)])
            print(f"YADE-hosted step, {n} grains, {t} thread(s): {hosted['per_step'][str(t)] * us:,.0f} µs = read states "
                  f"{r:,.0f} + contact step {c:,.0f} + write forces {w:,.0f} + O.step (NewtonIntegrator) {rest:,.0f}; "
                  f"standalone in the same process {hosted['standalone'][str(t)] * us:,.0f} µs")
    print()
    rows = [("standalone", n, r) for n, r in br.items()] + [("YADE-hosted", n, r) for (k, n), r in sorted(yd.items())
                                                            if k == "breakage"]
    for engine, n, r in rows:
        print(f"breakage, {engine}, {n} grains (1 thread): normal step {r['step'] * us:,.0f} µs; check where nothing "
              f"breaks {r['check'] * us:,.0f} µs ({r['check'] / r['step']:.2f} steps); {r['breaks']} breakage(s) "
              f"{r['breakage'] * 1e3:,.0f} ms (the fragments' set-up included); the step after "
              f"{r['after'] * 1e3:,.2f} ms ({r['after'] / r['step']:.1f} steps), as a run makes it (energy "
              f"settled) {r['after_run'] * 1e3:,.2f} ms ({r['after_run'] / r['step']:.1f} steps)")


def parse(argv):
    ap = argparse.ArgumentParser(prog="bench_pack.py", description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[125, 1000, 4000])
    ap.add_argument("--steps", type=int, default=60, help="steps per timed chunk")
    ap.add_argument("--repeat", type=int, default=3, help="chunks per thread count")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--native-max", type=int, default=1000, help="largest pack for YADE's native level-set DEM")
    ap.add_argument("--native-steps", type=int, default=20, help="steps of YADE's native run (its slope)")
    ap.add_argument("--breakage-max", type=int, default=1000, help="largest pack for the breakage timings")
    ap.add_argument("--no-yade", action="store_true")
    ap.add_argument("--no-native", action="store_true")
    ap.add_argument("--yade-part", action="store_true", help=argparse.SUPPRESS)
    return ap.parse_args(argv)


if __name__ == "__main__" or (IN_YADE and os.path.basename(sys.argv[0]) == "bench_pack.py"):
    _args = parse(sys.argv[1:])
    if _args.yade_part:
        yade_main(_args)
    else:
        main(_args)
