"""Convergence of the physics as the image is refined: crushing one angular grain, and the contact law against the node spacing.

Run with Debian's interpreter from the repository root::

    /usr/bin/python3 benchmarks/bench_convergence.py [--quick]

Tables (one function each; later sections add their own function and a line in ``main``):

1. :func:`crushing_table` — one angular grain of 0.75 mm (volume-equivalent), lying on
   its flat side between two plates (nodes as the set-ups place them), σ_B = 45 MPa, with
   breakage, at 24, 32, 48 and 64 voxels across (``--voxels`` for others), checked every
   :data:`CHECK_EVERY` steps and (issue 28) at the step the criterion is met; once with
   the top plate at 2 m/s (the paper's loading) and once at 0.5 m/s (``--speeds``).
   Printed: σ_T/σ_B of the grain at the breaking step, the load through it at the first
   fracture (the mean of the two plates' forces), each plate's force, and the plate
   travel at the first fracture, from the start and *beyond contact* (minus the initial
   gaps between the plates and the grain's nodes: a quarter voxel each before issue 28,
   none since). At 2 m/s the grain rings between the plates and each plate's force alone
   swings about the load (see :func:`first_fracture`); at 0.5 m/s by a quarter of that.
   Targets: the force and the travel within 10 % of the 64-voxel value from 32 voxels up
   (issue 11); the force within 5 % from 16 voxels up and 10 % at 10 (issue 28).
2. :func:`stiffness_table` — the secant stiffness ``50 N / δ`` of the grain pressed on a
   plane wall, and against a copy of itself, at node spacings of 1, 2 and 4 voxels (48
   voxels across), δ the approach from the first touch of the full-resolution surfaces.
   Target: the same at every spacing.
3. :func:`crushing_convergence_section` — crushing past the first fracture (issue 12):
   the same angular grain crushed to 0.2 mm at 32, 48 and 64 voxels, with
   ``bench_crushing.py``'s functions, eight runs a resolution with the grain turned about
   the loading axis (a symmetry of the test; one run past the first fracture is one
   sample of a cascade sensitive to rounding): the means of the grain count (fines
   excluded), B_r and the largest fragment's mass fraction (target: within 25 % between
   48 and 64 voxels), and a figure of the plate-force curves (``--figures DIR``: written
   there as ``crushing_convergence_force.png``; else beside the runs' outputs). About a quarter
   of an hour, two runs at a time; ``--no-crushing-convergence`` skips it
   (``--quick``: 24 and 32 voxels to 0.1 mm, three turns).

4. :func:`dt_table` (issue 22; off by default, ``--dt-table``) — the three-particle run at
   Table 1 to 0.4 mm with the step capped at 1, 2, 5, 10 and 20 ns and uncapped (the
   cap at :data:`UNCAPPED`, far above any stable step: the step is then safety × the
   critical step of the bodies in contact), :data:`DT_RUNS` runs a cap perturbed by a
   relative 1e-6 k of the top wall's speed (k = 0, 1, ...: the same run to the first
   fracture, one sample of the cascade after it), the breakage check every
   ``--dt-check`` s of simulated time (default 0.2 µs) whatever the step. Printed per
   cap: the mean and standard error of B_r at the end, the mean grain count, the original
   grains broken in each run, the energy residual (|residual| / wall work at the end)
   and the steps. Targets (issue 22, item 1): mean B_r and grains within 10 % (or one
   standard error) of the 1 ns values, the same originals broken, residual ≤ 1 %. A full
   run at 1 ns is 200,000 steps: the table takes hours here (``--dt-travel`` shortens it).

``--quick`` runs a short version (tables 1–2 at 24, 32 and 48 voxels, the spacings at 32
voxels; table 3 at 24 and 32 voxels to 0.1 mm). Tables 1 and 2 take under a minute here
(one grain: a few seconds a resolution), table 3 a few minutes. Tables 1 and 2 use only
what every version of the package since the layout has (setups, the standalone host, the
contact model), so that they can be run on an older checkout to give the "before" table.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from idem_yade import runner as sim  # noqa: E402
from idem_yade.experiments.setups import SingleSphereSetup  # noqa: E402
from idem_yade.hosts.standalone import StandaloneHost  # noqa: E402
from idem_yade.mechanics.contact import ContactModel, ContactParams  # noqa: E402
from idem_yade.particles import grains  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402

DIAMETER = 0.75e-3  # m, volume-equivalent
GRAIN = dict(angularity=0.6, elongation=1.25, seed=1000)  # the first grain of ThreeParticleSetup
STRENGTH = 45e6  # Pa, the validation strength


def angular_particle(voxels, node_spacing_vox=None):
    """The benchmark's angular grain at ``voxels`` across (same shape at every resolution).

    Nodes every ``node_spacing_vox`` voxels, or (None) as the experiments' set-ups place
    them (``SingleSphereSetup.particle``: a spacing in metres, where the code has it; 2
    voxels before issue 11).
    """
    h = DIAMETER / voxels
    mask = grains.angular_grain(voxels, **GRAIN)
    if node_spacing_vox is None:
        setup = SingleSphereSetup(grain_voxels=voxels)
        if hasattr(setup, "particle"):
            return setup.particle(mask, h)
        return ImageParticle.from_mask(mask, h, density=2650.0)
    return ImageParticle.from_mask(mask, h, density=2650.0, node_spacing=node_spacing_vox * h)


# ---------------------------------------------------------------------------------------
# 1. crushing between plates
# ---------------------------------------------------------------------------------------


#: Steps between breakage checks: 0.04 µm of plate travel at 2 m/s and 1 ns (the set-ups'
#: 200 steps would quantise the travel at first fracture in 0.4 µm, ~10 % of it).
CHECK_EVERY = 20


def _initial_gaps(host, particle):
    """The two plates' initial clearance to the grain, summed, m: the plates' distance less the grain's node height."""
    ids, pos, *_ = host.wall_state()
    (view,) = host.bodies()
    z = (particle.nodes @ _rot(view.quat).T)[:, 2]
    return float(abs(pos[0, 2] - pos[1, 2]) - (z.max() - z.min()))


def _rot(quat):
    from idem_yade.particles.frames import quat_to_matrix

    return quat_to_matrix(np.asarray(quat, dtype=np.float64))


def first_fracture(voxels, *, max_travel=60e-6, check_every=CHECK_EVERY, speed=2.0):
    """Crush the grain between plates until it first breaks (a breakage check every ``check_every`` steps).

    Where the package has it (issue 28), the run's criterion watch breaks the grain at the
    step its σ_T first passes σ_B, whatever ``check_every``; the row is taken there.

    Returns a dict: ``voxels``; ``force`` (N), the load through the grain at the check
    that broke it, the mean of the two plates' forces; ``top`` and ``bottom`` (N), each
    plate's force there; ``ratio``, σ_T/σ_B of the breaking grain there (its own σ_B at its size); ``travel`` (m,
    top plate since the start); ``beyond`` (m, travel minus the two initial gaps between
    the plates and the grain's nodes); ``fragments``, ``steps``, ``seconds``; the forces
    are NaN if it did not break within ``max_travel``.

    Why the mean: at 2 m/s the grain rings between the plates (the top plate strikes it;
    a period of about 1.5 µs against the 5–8 µs to the first fracture), so each plate's
    force alone swings by ±25 % about their mean, in antiphase, and at which phase the
    criterion is met varies with everything (the resolution included). The criterion
    reads the stress from both plates' forces (Eq. 10), and their mean is the load it
    sees; in a quasi-static test the two are equal.
    """
    t0 = time.perf_counter()
    setup = SingleSphereSetup(grain_voxels=voxels, strength=STRENGTH, top_velocity=speed)
    particle = angular_particle(voxels)
    scene = setup.build(particles=[particle])
    host = StandaloneHost(scene)
    gaps = _initial_gaps(host, particle)
    run = sim.Simulation(host, 10**9, config=sim.breakage_config(setup), check_every=check_every,
                         output_every=10**9)
    ids, pos, *_ = host.wall_state()
    top = list(ids).index(host.top_wall)
    z0 = pos[top, 2]
    bottom = 1 - top
    out = dict(voxels=voxels, force=math.nan, top=math.nan, bottom=math.nan, travel=math.nan, beyond=math.nan,
               fragments=0, ratio=math.nan)
    check = run.check_breakage
    # the grain's own strength: σ_B at its size (size hardening, σ_B(d) = σ_0 (d/d_0)^(-3/m))
    strength = float(next(iter(scene.bodies.values())).meta["strength"])

    def check_and_read():  # the plates at the check that breaks the grain (the run's own loop calls it)
        ids, pos, normal, vel, force = host.wall_state()
        travel = z0 - pos[top, 2]
        f_top = float(-force[top] @ normal[top])
        f_bottom = float(-force[bottom] @ normal[bottom])
        events = check()
        if events and not out["fragments"]:
            out.update(force=0.5 * (f_top + f_bottom), top=f_top, bottom=f_bottom, travel=travel,
                       beyond=travel - gaps, fragments=len(events[0].fragments),
                       ratio=events[0].sigma_T / strength)
        return events

    run.check_breakage = check_and_read
    while not out["fragments"]:
        if hasattr(run, "run_for"):
            run.run_for(check_every)
        else:  # (an old checkout)
            host.advance(check_every, want_details=True)
            check_and_read()
        ids, pos, *_ = host.wall_state()
        if z0 - pos[top, 2] > max_travel:
            break
    out.update(steps=host.step, seconds=time.perf_counter() - t0)
    return out


#: The resolution the others are compared with (issue 11: "within 10 % of the 64-voxel value").
REFERENCE_VOXELS = 64

#: The plate speeds of table 1, m/s: the paper's loading, and a quarter of it, where the
#: grain's ringing between the plates (amplitude v √(m k)) is a quarter as large.
SPEEDS = (2.0, 0.5)


def crushing_table(voxel_list=(24, 32, 48, 64), *, speed=2.0, reference=REFERENCE_VOXELS):
    """Rows of :func:`first_fracture` at each resolution (top plate at ``speed`` m/s).

    Each row also gets its ratios to the row at ``reference`` voxels (the finest row if
    there is none): ``force_ratio`` (the load), ``top_ratio`` and ``beyond_ratio``.
    """
    rows = [first_fracture(n, speed=speed) for n in voxel_list]
    ref = next((r for r in rows if r["voxels"] == reference), rows[-1])
    for r in rows:
        r["speed"] = speed
        r["reference"] = ref["voxels"]
        r["force_ratio"] = r["force"] / ref["force"]
        r["top_ratio"] = r["top"] / ref["top"]
        r["beyond_ratio"] = r["beyond"] / ref["beyond"]
    return rows


def crushing_verdict(rows, *, tol=0.10, lowest=32):
    """Which of the load, the top plate's force and the travel beyond contact stay within ``tol`` of the reference from ``lowest`` voxels up."""
    kept = [r for r in rows if r["voxels"] >= lowest]
    return {key: all(abs(r[key] - 1.0) <= tol for r in kept) for key in ("force_ratio", "top_ratio", "beyond_ratio")}


def print_crushing(rows):
    r0 = rows[0]
    print(f"1. one angular grain (d = {DIAMETER * 1e3:g} mm, angularity 0.6, elongation 1.25) crushed between plates, "
          f"{r0['speed']:g} m/s, σ_B = {STRENGTH / 1e6:g} MPa: first fracture (ratios to {r0['reference']} voxels)")
    print(f"{'voxels':>7}{'σT/σB':>7}{'load (N)':>10}{'ratio':>7}{'top (N)':>9}{'ratio':>7}{'bottom (N)':>12}"
          f"{'travel (µm)':>13}{'beyond contact (µm)':>21}{'ratio':>7}{'pieces':>8}{'steps':>8}{'time (s)':>10}")
    for r in rows:
        print(f"{r['voxels']:>7d}{r['ratio']:>7.3f}{r['force']:>10.2f}{r['force_ratio']:>7.3f}{r['top']:>9.2f}"
              f"{r['top_ratio']:>7.3f}{r['bottom']:>12.2f}{r['travel'] * 1e6:>13.2f}{r['beyond'] * 1e6:>21.2f}"
              f"{r['beyond_ratio']:>7.3f}{r['fragments']:>8d}{r['steps']:>8d}{r['seconds']:>10.1f}")
    v = crushing_verdict(rows)
    yes = {True: "yes", False: "NO"}
    print(f"within 10 % from 32 voxels up (target): load {yes[v['force_ratio']]}, top plate {yes[v['top_ratio']]}, "
          f"travel beyond contact {yes[v['beyond_ratio']]}")
    f1 = {r["voxels"]: abs(r["force_ratio"] - 1.0) for r in rows}
    print("F1 (load) within 5 % from 16 voxels up and 10 % at 10 (issue 28's goal): "
          + yes[all(e <= 0.05 for n, e in f1.items() if n >= 16) and all(e <= 0.10 for n, e in f1.items() if n < 16)]
          + " (largest: " + ", ".join(f"{n}: {100 * e:.1f} %" for n, e in f1.items()) + ")")
    print("(σT/σB: the breaking grain's Tresca stress over its strength at the breaking step;")
    print(" load = the mean of the two plates' forces at the check that broke the grain, the load the criterion")
    print(" sees; each plate's force swings about it as the grain rings between them: first_fracture's docstring)")


# ---------------------------------------------------------------------------------------
# 2. contact stiffness against node spacing
# ---------------------------------------------------------------------------------------


def _bisect(fn, lo, hi, target, n=60):
    """δ in [lo, hi] with fn(δ) = target, fn increasing."""
    for _ in range(n):
        mid = 0.5 * (lo + hi)
        if fn(mid) < target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def secant_stiffness(particle, *, force=50.0):
    """Secant stiffness ``force / δ`` (N/m) of the grain on a wall and against a copy of itself.

    Wall: the grain (body frame = world) above the plane z = 0, δ = depth of its lowest
    full-resolution surface point below the plane. Pair: a copy of the grain turned by
    180° about x above it, δ = approach from the height where the full-resolution
    surfaces first touch. No friction, no motion: the force of the springs alone.
    """
    zero3 = np.zeros((1, 3))
    verts, _ = particle.surface_mesh("body")
    z_low = float(verts[:, 2].min())
    wall = ContactModel(ContactParams(mu=0.0))
    wall.add_body(0, particle)
    wall.add_wall(1, (0.0, 0.0, 1.0))
    q = np.array([[1.0, 0.0, 0.0, 0.0]])

    def f_wall(d):
        pos = np.array([[0.0, 0.0, -z_low - d]])
        return float(wall.compute(wall.ids, pos, q, zero3, zero3, zero3, zero3, 1e-9).force[0, 2])

    r = particle.bounding_radius
    d_wall = _bisect(f_wall, 0.0, 0.2 * r, force)
    pos = np.array([[0.0, 0.0, -z_low - d_wall]])
    n_wall = wall.compute(wall.ids, pos, q, zero3, zero3, zero3, zero3, 1e-9, want_details=True).node_forces(0).n

    flip = np.diag([1.0, -1.0, -1.0])  # 180° about x: the copy shows the same face downwards
    up_verts = verts @ flip.T
    quats = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])

    def touching(z):  # do the full-resolution surfaces overlap with the copy's centroid at height z?
        d1, _ = particle.distance(up_verts + [0.0, 0.0, z])
        d2, _ = particle.distance((verts - [0.0, 0.0, z]) @ flip)
        return max(d1.max(), d2.max()) > 0.0

    lo, hi = 0.0, 2.5 * r
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if touching(mid):
            lo = mid
        else:
            hi = mid
    z_touch = hi
    pair = ContactModel(ContactParams(mu=0.0))
    pair.add_body(0, particle)
    pair.add_body(1, particle)
    zero = np.zeros((2, 3))

    def f_pair(d):
        pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, z_touch - d]])
        return float(pair.compute(pair.ids, pos, quats, zero, zero, None, None, 1e-9).force[1, 2])

    d_pair = _bisect(f_pair, 0.0, 0.2 * r, force)
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, z_touch - d_pair]])
    n_pair = pair.compute(pair.ids, pos, quats, zero, zero, None, None, 1e-9, want_details=True).node_forces(1).n
    return dict(wall=force / d_wall, wall_delta=d_wall, wall_nodes=n_wall, pair=force / d_pair, pair_delta=d_pair,
                pair_nodes=n_pair)


def stiffness_table(voxels=48, spacings=(1, 2, 4), force=50.0):
    """Rows: node spacing (voxels), nodes, secant stiffness on a wall and grain–grain at ``force`` N."""
    rows = []
    for s in spacings:
        p = angular_particle(voxels, s)
        k = secant_stiffness(p, force=force)
        rows.append(dict(spacing=s, nodes=p.n_nodes, voxels=voxels, force=force, **k))
    return rows


def print_stiffness(rows):
    r0 = rows[0]
    print(f"2. secant stiffness at {r0['force']:g} N of the same grain ({r0['voxels']} voxels across) "
          f"against the node spacing")
    print(f"{'spacing (vox)':>14}{'nodes':>8}{'wall k (N/m)':>15}{'δ (µm)':>9}{'in contact':>12}"
          f"{'pair k (N/m)':>15}{'δ (µm)':>9}{'in contact':>12}")
    for r in rows:
        print(f"{r['spacing']:>14g}{r['nodes']:>8d}{r['wall']:>15.3e}{r['wall_delta'] * 1e6:>9.3f}{r['wall_nodes']:>12d}"
              f"{r['pair']:>15.3e}{r['pair_delta'] * 1e6:>9.3f}{r['pair_nodes']:>12d}")
    print("(in contact: the penetrating nodes that carry the force, both bodies' for the pair)")
    ks = [r["wall"] for r in rows]
    kp = [r["pair"] for r in rows]
    print(f"spread (max/min): wall {max(ks) / min(ks):.3f}, pair {max(kp) / min(kp):.3f}; target: 1")


def crushing_convergence_section(voxel_list=(32, 48, 64), travel=0.2e-3, *, figures=None, out_root=None,
                                 azimuths=None):
    """Table 3: the crushing convergence of ``bench_crushing.py`` (its functions), printed, and its force figure.

    Returns the rows of :func:`bench_crushing.crushing_convergence` (``azimuths``: its turns of
    the grain, None → its default eight); the figure goes to
    ``figures/crushing_convergence_force.png``, or beside the runs when ``figures`` is None.
    """
    import tempfile
    from pathlib import Path

    here = os.path.dirname(os.path.abspath(__file__))
    if here not in sys.path:
        sys.path.insert(0, here)
    import bench_crushing

    root = Path(out_root) if out_root is not None else Path(tempfile.mkdtemp(prefix="crushing_convergence_"))
    kw = {} if azimuths is None else dict(azimuths=tuple(azimuths))
    rows = bench_crushing.crushing_convergence(tuple(voxel_list), travel, root, **kw)
    bench_crushing.print_convergence(rows, number=3)
    path = Path(figures if figures is not None else root) / "crushing_convergence_force.png"
    print("wrote", bench_crushing.plot_force_curves(rows, path))
    return rows


#: The cap of an "uncapped" run, s: far above any stable step of these grains (whole grains allow 1.8e-8 s).
UNCAPPED = 1.0e-6
#: Perturbed runs per cap in :func:`dt_table`.
DT_RUNS = 4


def _dt_run(cap, k, *, travel, check_interval, out):
    from idem_yade.experiments.setups import ThreeParticleSetup
    from idem_yade.results import analysis

    setup = ThreeParticleSetup(dt=UNCAPPED if cap is None else cap, top_velocity=2.0 * (1.0 + 1e-6 * k),
                               target_displacement=travel, check_interval=check_interval)
    t0 = time.perf_counter()
    run = sim.run_standalone(setup, out, progress=False, vtk=False, checkpoint_seconds=None)
    ts = analysis.load_timeseries(out)
    summary = analysis.breakage_summary(out)
    work = float(ts["energy_wall_work"][-1] + ts["energy_gravity_work"][-1])
    return dict(cap=cap, k=k, br=float(ts["relative_breakage"][-1]), grains=int(ts["grain_count"][-1]),
                broken=tuple(summary.originals_broken), residual=abs(float(ts["energy_residual"][-1])) / work,
                steps=int(run.host.step), wall=time.perf_counter() - t0, travel=run.top_displacement())


def dt_table(caps=(1e-9, 2e-9, 5e-9, 10e-9, 20e-9, None), runs=DT_RUNS, *, travel=0.4e-3, check_interval=2e-7,
             out_root=None):
    """Rows of :func:`_dt_run` for each cap (None: :data:`UNCAPPED`) and perturbation ``k < runs``."""
    import shutil
    import tempfile

    root = out_root or tempfile.mkdtemp(prefix="dt_table_")
    rows = []
    try:
        for cap in caps:
            for k in range(runs):
                out = os.path.join(root, f"cap{cap}_k{k}")
                rows.append(_dt_run(cap, k, travel=travel, check_interval=check_interval, out=out))
                r = rows[-1]
                print(f"  cap {_cap_text(cap)} run {k}: B_r {r['br']:.3f}, {r['grains']} grains, broken "
                      f"{list(r['broken'])}, residual {r['residual'] * 100:.2f} %, {r['steps']:,} steps, "
                      f"{r['wall']:.0f} s", flush=True)
    finally:
        if out_root is None:
            shutil.rmtree(root, ignore_errors=True)
    return rows


def _cap_text(cap):
    return "none" if cap is None else f"{cap * 1e9:g} ns"


def print_dt_table(rows, *, travel, check_interval):
    print(f"three-particle run to {travel * 1e3:g} mm, checks every {check_interval * 1e6:g} µs of simulated time")
    print(f"{'cap':>8}{'runs':>6}{'B_r mean':>10}{'± s.e.':>8}{'grains':>8}{'originals broken':>24}"
          f"{'residual %':>14}{'steps':>20}")
    for cap in dict.fromkeys(r["cap"] for r in rows):
        rs = [r for r in rows if r["cap"] == cap]
        br = np.array([r["br"] for r in rs])
        se = br.std(ddof=1) / math.sqrt(br.size) if br.size > 1 else math.nan
        res = [r["residual"] * 100 for r in rs]
        steps = [r["steps"] for r in rs]
        broken = " ".join("".join(str(i) for i in r["broken"]) or "-" for r in rs)
        print(f"{_cap_text(cap):>8}{len(rs):>6}{br.mean():>10.3f}{se:>8.3f}{np.mean([r['grains'] for r in rs]):>8.1f}"
              f"{broken:>24}{min(res):>7.2f}–{max(res):<6.2f}{min(steps):>10,}–{max(steps):<9,}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="short version: 24, 32 and 48 voxels; spacings at 32; table 3 at 24 and 32 voxels to 0.1 mm")
    ap.add_argument("--voxels", type=int, nargs="+", help="resolutions of table 1 (default 24 32 48 64)")
    ap.add_argument("--speeds", type=float, nargs="+", default=list(SPEEDS), help="plate speeds of table 1, m/s")
    ap.add_argument("--no-crushing-convergence", action="store_true",
                    help="skip table 3 (crushing to 0.2 mm at 32, 48, 64 voxels: several minutes)")
    ap.add_argument("--figures", default=None, help="write table 3's figure here (e.g. docs/figures)")
    ap.add_argument("--dt-table", action="store_true",
                    help="table 4 only: the three-particle run at step caps 1-20 ns and uncapped (hours)")
    ap.add_argument("--dt-runs", type=int, default=DT_RUNS, help="table 4: perturbed runs a cap")
    ap.add_argument("--dt-travel", type=float, default=0.4e-3, help="table 4: travel of the top wall, m")
    ap.add_argument("--dt-check", type=float, default=2e-7, help="table 4: simulated time between checks, s")
    ap.add_argument("--dt-caps", type=float, nargs="+", default=None,
                    help="table 4: step caps, s (0: uncapped; default 1 2 5 10 20 ns and uncapped)")
    args = ap.parse_args(argv)
    if args.dt_table:
        caps = (1e-9, 2e-9, 5e-9, 10e-9, 20e-9, None) if args.dt_caps is None else \
            tuple(None if c == 0 else c for c in args.dt_caps)
        rows = dt_table(caps, args.dt_runs, travel=args.dt_travel, check_interval=args.dt_check)
        print_dt_table(rows, travel=args.dt_travel, check_interval=args.dt_check)
        return
    if any(not (math.isfinite(v) and v > 0.0) for v in args.speeds):
        ap.error(f"--speeds must be positive speeds in m/s, got {args.speeds}")
    t0 = time.perf_counter()
    voxels = tuple(args.voxels or ((24, 32, 48) if args.quick else (24, 32, 48, 64)))
    for speed in args.speeds:
        print_crushing(crushing_table(voxels, speed=speed))
        print()
    print_stiffness(stiffness_table(voxels=32) if args.quick else stiffness_table())
    if not args.no_crushing_convergence:
        print()
        if args.quick:
            crushing_convergence_section((24, 32), 0.1e-3, figures=args.figures, azimuths=(0.0, 30.0, 60.0))
        else:
            crushing_convergence_section(figures=args.figures)
    print(f"\n(total {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
