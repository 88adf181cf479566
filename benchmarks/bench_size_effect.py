"""The size effect of the first fracture (issue 21): single spheres of 0.5, 1 and 2 mm crushed between plates.

Run with Debian's interpreter from the repository root::

    /usr/bin/python3 benchmarks/bench_size_effect.py             # 3 sizes x 8 members, with and without scatter
    /usr/bin/python3 benchmarks/bench_size_effect.py --members 4 --voxels 12

What it measures: the top-plate force F at the first breakage of each sphere, as F/d²
(Pa), for each size the mean and the value 37 % of the members exceed (the
characteristic strength's percentile of a Weibull), and the slope of ln(F/d²) against
ln d, fitted by least squares over every member. McDowell & Bolton's size effect, which
every grain's strength follows (docs/design.md §5, σ_B(d) = σ_0 (d/d_0)^(−3/m)), predicts
−3/m: −1 at m = 3; the goal is −1 ± 0.2.

How: each sphere is the same voxel sphere (``--voxels`` across, node spacing two voxels,
so the three sizes are geometrically similar discretisations), σ_0 = 45 MPa at d_0 = 1 mm,
m = 3, the top plate at SPEED = 0.05 m/s (Table 1 has 2 m/s, which loads a lone sphere dynamically: see SPEED) from contact (:func:`touching`), breakage checked every ``--check-every``
steps, the run stopped at the first breakage. The members of a size are the sphere
turned about the loading axis by 11.25° × k (a symmetry of the test that changes only
the rounding, as in ``bench_crushing.py``) and, with scatter (``random_strength``), the
Weibull draw of seed k, of survival probability exp[−(d/d_0)³ (σ/σ_0)^m]. Without scatter
the members differ only by the turn. Nothing here is asserted; times are of this machine.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_crushing import turn_about_loading_axis  # noqa: E402

from idem_yade import runner as sim  # noqa: E402
from idem_yade.experiments.setups import SingleSphereSetup  # noqa: E402
from idem_yade.hosts.standalone import StandaloneHost  # noqa: E402

SIZES = (0.5e-3, 1.0e-3, 2.0e-3)  # m
STRENGTH = 45e6  # Pa, σ_0 at D0
D0 = 1.0e-3  # m
M = 3.0
SPEED = 0.05  # m/s, the top plate: slower than Table 1's 2 m/s, so that the sphere is loaded quasi-statically (1 mm, 12 voxels: F = 62, 55, 50 N at 0.5, 0.2, 0.05 m/s; π/3 σ_B d² = 47 N)


def touching(scene):
    """Close the set-up's gaps: the sphere's lowest node on the bottom plate, the top plate on its highest.

    The set-up leaves a quarter voxel at each plate (issue 28's business), so the top plate
    would shove the sphere onto the bottom plate at 2 m/s and the first "fracture" would
    be that impact (the same F whatever σ_B, at a travel ∝ d). Loading from contact
    measures the strength instead.
    """
    (body,) = scene.bodies.values()
    from idem_yade.particles.frames import quat_to_matrix

    z = (body.particle.nodes @ quat_to_matrix(body.quat).T)[:, 2] + body.pos[2]
    bottom = scene.walls[scene.bottom_wall]
    body.pos = body.pos - np.array([0.0, 0.0, z.min() - bottom.point[2]])
    top = scene.walls[scene.top_wall]
    top.point = np.array([top.point[0], top.point[1], z.max() - z.min() + bottom.point[2]])
    top.initial_point = top.point.copy()


def first_fracture(diameter, voxels, member, *, scatter, check_every=20, particle=None, speed=SPEED):
    """Crush one sphere until it first breaks; returns ``(F, strength, steps, seconds)``.

    ``F`` is the top plate's force (N) at the check that broke it, ``strength`` the
    sphere's σ_B (Pa), NaN for F when the plate has travelled a fifth of the diameter
    without a breakage. ``particle``: the sphere's ImageParticle, to build it once per size.
    """
    t0 = time.perf_counter()
    setup = SingleSphereSetup(diameter=diameter, grain_voxels=voxels, strength=STRENGTH, reference_diameter=D0,
                              weibull_modulus=M, node_spacing=2.0 * diameter / voxels, random_strength=scatter,
                              strength_seed=member, check_every=check_every, top_velocity=speed)
    scene = setup.build(particles=None if particle is None else [particle])
    turn_about_loading_axis(scene, 11.25 * member)
    (body,) = scene.bodies.values()
    touching(scene)
    host = StandaloneHost(scene)
    n_max = int(math.ceil(0.2 * diameter / (setup.top_velocity * setup.dt)))
    run = sim.Simulation(host, n_max, config=sim.breakage_config(setup), check_every=check_every,
                         output_every=10**9)
    top = list(host.wall_state()[0]).index(host.top_wall)
    force = math.nan
    while host.step < n_max:
        run.run_for(check_every)
        if run.events:
            force = float(np.linalg.norm(host.wall_state()[4][top]))
            break
    return force, float(body.meta["strength"]), host.step, time.perf_counter() - t0


def table(sizes=SIZES, voxels=12, members=8, check_every=10):
    """Rows ``(scatter, d, F/d² of each member)`` and the fitted slopes ``{scatter: slope}``."""
    rows, slopes = [], {}
    for scatter in (False, True):
        xs, ys = [], []
        for d in sizes:
            p = SingleSphereSetup(diameter=d, grain_voxels=voxels, node_spacing=2.0 * d / voxels).build()
            (p,) = [b.particle for b in p.bodies.values()]
            out = [first_fracture(d, voxels, k, scatter=scatter, check_every=check_every, particle=p)
                   for k in range(members)]
            q = np.array([f / d**2 for f, *_ in out])
            rows.append(dict(scatter=scatter, d=d, q=q, strength=np.array([s for _, s, *_ in out]),
                             steps=int(np.mean([n for *_, n, _ in out])), seconds=sum(t for *_, t in out)))
            ok = np.isfinite(q)
            xs += [math.log(d)] * int(ok.sum())
            ys += np.log(q[ok]).tolist()
        slopes[scatter] = float(np.polyfit(xs, ys, 1)[0]) if len(set(xs)) > 1 else math.nan
    return rows, slopes


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--voxels", type=int, default=12)
    ap.add_argument("--members", type=int, default=8)
    ap.add_argument("--check-every", type=int, default=10)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows, slopes = table(voxels=a.voxels, members=a.members, check_every=a.check_every)
    print(f"first fracture of single spheres, {a.voxels} voxels across, sigma_0 = {STRENGTH / 1e6:g} MPa at "
          f"d_0 = {D0 * 1e3:g} mm, m = {M:g}, {a.members} members a size, check every {a.check_every} steps")
    print("| scatter | d (mm) | mean F/d² (MPa) | 37 % F/d² (MPa) | min–max (MPa) | mean σ_B (MPa) | steps | s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        q = r["q"][np.isfinite(r["q"])] / 1e6
        print(f"| {'yes' if r['scatter'] else 'no'} | {r['d'] * 1e3:g} | {q.mean():.2f} | {np.quantile(q, 0.63):.2f} | "
              f"{q.min():.2f}–{q.max():.2f} | {r['strength'].mean() / 1e6:.2f} | {r['steps']} | {r['seconds']:.0f} |"
              + ("" if q.size == r["q"].size else f" ({r['q'].size - q.size} unbroken)"))
    for s, v in slopes.items():
        print(f"slope of ln(F/d²) vs ln d, {'with' if s else 'without'} scatter: {v:+.3f} (goal {-3.0 / M:+.2f} ± 0.2)")
    print(f"{time.perf_counter() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
