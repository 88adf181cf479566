"""Seconds per breakage, from the criterion to the fragments ready as particles, by stage.

Run with Debian's interpreter from the repository root::

    /usr/bin/python3 benchmarks/bench_breakage.py [--sizes 32 64 128] [--repeat R]

For grains whose bounding box is about N³ voxels (N = 32, 64, 128) it times
``breakage.break_particle`` on two cases:

- ``sphere``: a voxel sphere N across, squeezed at its poles (two contacts, one sheet,
  splitting);
- ``angular``: an angular grain (``grains.angular_grain``) in an N³ box, pressed at its
  top and resting on two bottom contacts (three contacts, two sheets, fragmentation).

Stages (``BreakResult.timings``): stress (Eq. 10–12 and the criterion), field (voxels,
loads, snapping, Boussinesq field and cost), dijkstra (the voxel path and its
refinement), sheet, split (sides, labelling, merging), particles (one ``ImageParticle``
per fragment). Targets (issue 4), per breakage: <= 0.3 s at 64³ and <= 3 s at 128³. The
machine is shared: the table shows the best of ``--repeat`` runs (numba compilation
happens in a warm-up run first).

Then, for the demo grain (``idem_yade.results.fracture_demo``, 48 voxels, three loads),
what the cost does, for the stress cost and the uniform one: the cost contrast (the
fraction of the grain's voxels with C > 0.9 in each couple's cost; the linear inversion
of docs/design.md §5's first reading beside it) and each sheet's rms distance from its
best-fit plane, in voxels.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from idem_yade.breakage import breaker as breakage  # noqa: E402
from idem_yade.particles import grains  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402

VOXEL = 1e-5  # m
TARGETS = {64: 0.3, 128: 3.0}


def _extreme(p, direction):
    """Grid-frame centre of the grain voxel farthest along ``direction``."""
    idx = np.argwhere(p.mask)
    return p.field_origin + VOXEL * idx[int(np.argmax(idx @ np.asarray(direction, dtype=np.float64)))]


def case(kind, n):
    """(particle, break_particle keyword arguments) of one benchmark case."""
    if kind == "sphere":
        p = ImageParticle.from_mask(grains.sphere(n), VOXEL, density=2650.0)
        c = p.centroid
        r = 0.5 * n * VOXEL
        pts = np.array([c + [0, 0, r], c - [0, 0, r]])
        forces = np.array([[0, 0, -1.0], [0, 0, 1.0]])
    elif kind == "angular":
        # an equivalent diameter of 0.8 N puts the grain's box at about N³
        p = ImageParticle.from_mask(grains.angular_grain(0.8 * n, angularity=0.6, elongation=1.2, seed=1),
                                    VOXEL, density=2650.0)
        pts = np.array([_extreme(p, (0.1, 0.1, 1.0)), _extreme(p, (-0.8, 0.1, -1.0)), _extreme(p, (0.8, -0.1, -1.0))])
        forces = np.array([[-0.1, 0.0, -2.0], [0.2, 0.0, 1.0], [-0.1, 0.0, 1.0]])
    else:
        raise ValueError(kind)
    kw = dict(
        pos=np.zeros(3),
        rot=p.axes.copy(),  # world = grid − centroid
        vel=np.zeros(3),
        angvel=np.zeros(3),
        patch_points=pts - p.centroid,
        patch_forces=forces,
        strength=1e-3,
        config=breakage.BreakageConfig(coupling_fraction=0.4),
    )
    return p, kw


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[32, 64, 128])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    warm_p, warm_kw = case("angular", 24)
    breakage.break_particle(warm_p, **warm_kw)  # compile / load the numba kernels
    stages = breakage.STAGES
    head = f"{'case':>8} {'box':>12} {'voxels':>8} {'frags':>5} " + " ".join(f"{s:>9}" for s in stages)
    head += f" {'total s':>8} {'target':>7}"
    print(head)
    print("-" * len(head))
    ok = True
    for n in args.sizes:
        for kind in ("sphere", "angular"):
            p, kw = case(kind, n)
            best = None
            for _ in range(max(1, args.repeat)):
                t = time.perf_counter()
                res = breakage.break_particle(p, **kw)
                wall = time.perf_counter() - t
                if not res.broken:
                    raise RuntimeError(f"{kind} {n}: did not break: {res.reason}")
                if best is None or wall < best[0]:
                    best = (wall, res)
            wall, res = best
            box = "×".join(str(int(s)) for s in np.ptp(np.argwhere(p.mask), axis=0) + 1)
            target = TARGETS.get(n)
            mark = "" if target is None else ("ok" if wall <= target else "MISSED")
            ok &= mark != "MISSED"
            row = f"{kind:>8} {box:>12} {p.n_voxels:>8} {len(res.fragments):>5} "
            row += " ".join(f"{res.timings[s]:>9.4f}" for s in stages)
            row += f" {wall:>8.3f} {mark:>7}"
            print(row, flush=True)
    contrast()
    return 0 if ok else 1


def contrast(size=48):
    """Print the demo grain's cost contrast and sheet planarity for both costs."""
    from idem_yade.breakage import fracture as fr
    from idem_yade.results import fracture_demo

    p = fracture_demo.demo_particle(size)
    grain = fr.GrainVoxels.from_particle(p)
    print(f"\ndemo grain, {size} voxels, three loads:")
    print(f"{'cost':>8} {'C > 0.9 per couple':>22} {'(linear form)':>16} {'sheet rms from plane (voxels)':>32}")
    for cost in ("stress", "uniform"):
        _, res, _, _ = fracture_demo.demo_breakage(particle=p, cost=cost)
        fracs, linear = [], []
        for members in res.field_members:
            sub = res.loads.subset(members)
            if cost == "stress":
                c = fr.Cost.stress(grain, sub).voxels
            else:
                c = fr.Cost.uniform(grain).voxels
            s = fr.boussinesq_field(grain.points, sub.points, sub.forces, radii=sub.radii)
            fracs.append(f"{np.mean(c > 0.9):.1%}")
            linear.append(f"{np.mean((s.max() - s) / (s.max() - s.min()) > 0.9):.1%}")
        rms = ", ".join(f"{sh.plane_deviation() / p.voxel_size:.2f}" for sh in res.sheets)
        print(f"{cost:>8} {', '.join(fracs):>22} {', '.join(linear):>16} {rms:>32}", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
