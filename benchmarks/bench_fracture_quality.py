"""How much the stress shapes the fracture, and whether the fragments depend on the image resolution.

Run with Debian's interpreter from the repository root::

    /usr/bin/python3 benchmarks/bench_fracture_quality.py [--sizes 32 48 96] [--quick]

It prints the numbers of issue 10, each for the Boussinesq cost and, where it says so,
for a uniform cost (the geodesic reference: what the fracture would be without the
stress):

1. **contrast** — the demo grain (``grains.angular_grain(48, angularity=0.7,
   elongation=1.4, seed=3)``, 0.75 mm) under two opposite 80 N loads at its top and
   bottom: the fraction of voxels with C > 0.9 and C > 0.99, S at mid-span / S_max,
   the path's largest distance from the chord, the sheet's rms distance from its
   best-fit plane, and the share of voxels on another side than with the uniform cost;
2. **lateral load** — a sphere (32 and 48 voxels, 0.75 mm) under two polar loads and a
   lateral one at its equator (0, 25, 45, 65 % of the polar load): the path's mean
   displacement toward the lateral load and the sheet's, relative to the uniform cost's,
   with the sheet's orientation pinned (one angle: its normal points at the lateral
   load), in voxels;
3. **three loads** — the demo's three oblique loads at 48 voxels: each sheet's rms
   distance from its best-fit plane, stress and uniform cost;
4. **resolution** — the demo grain at each of ``--sizes`` voxels across, loaded at the
   same three physical points (taken on the finest grain) with the same patch radius
   (30 µm): the fragments' volume fractions, and each fragment's overlap (IoU) with its
   counterpart on the finest grid, on the voxels inside both grains (nearest-voxel
   resampling), and S_max.

The script runs on any version of the package that has ``break_particle`` (it feels for
``patch_radii`` and ``BreakageConfig.cost``), so the same numbers can be taken before and
after a change of the method.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from idem_yade.breakage import breaker as bk  # noqa: E402
from idem_yade.breakage import fracture as fr  # noqa: E402
from idem_yade.particles import grains  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402

D = 0.75e-3  # grain diameter, m
RADIUS = 30e-6  # contact patch radius, m
MIN_FRACTION = 0.03  # pieces below this fraction of the grain join a neighbour (the same at every resolution)
NEW_API = "patch_radii" in inspect.signature(bk.break_particle).parameters
HAS_COST = "cost" in {f.name for f in dataclasses.fields(bk.BreakageConfig)}

DEMO_DIRS = np.array([(0.15, 0.1, 1.0), (-0.8, 0.1, -1.0), (0.8, -0.1, -1.0)])
DEMO_FORCES = np.array([[-0.25, 0.1, -2.0], [0.35, -0.05, 1.0], [-0.1, -0.05, 1.0]])
DEMO_FORCES[1:] *= -DEMO_FORCES[0, 2] / DEMO_FORCES[1:, 2].sum()


def demo_particle(size):
    return ImageParticle.from_mask(grains.angular_grain(size, angularity=0.7, elongation=1.4, seed=3), D / size,
                                   density=2650.0)


def extreme(p, direction):
    """Grid-frame centre of the grain voxel farthest along ``direction``, relative to the centroid, m."""
    idx = np.argwhere(p.mask)
    best = idx[int(np.argmax(idx @ np.asarray(direction, dtype=np.float64)))]
    return p.field_origin + p.voxel_size * best - p.centroid


def brk(p, rel_points, forces, *, uniform=False, radius=RADIUS, **cfg):
    """break_particle with the world = the grid about the centroid; None when it cannot run."""
    kw = dict(pos=np.zeros(3), rot=p.axes.copy(), vel=np.zeros(3), angvel=np.zeros(3),
              patch_points=np.asarray(rel_points, dtype=np.float64), patch_forces=np.asarray(forces, dtype=np.float64),
              strength=1e-3)
    if NEW_API:
        kw["patch_radii"] = np.full(len(rel_points), radius)
    cfg.setdefault("coupling_fraction", 0.4)
    if uniform:
        if not HAS_COST:
            return _uniform_legacy(p, rel_points, forces, **cfg)
        cfg["cost"] = "uniform"
    return bk.break_particle(p, config=bk.BreakageConfig(**cfg), **kw)


@dataclasses.dataclass
class _Legacy:
    sheets: tuple
    paths: tuple
    couples: tuple


def _uniform_legacy(p, rel_points, forces, n_angles=24, coupling_fraction=0.4, **_):
    """The uniform-cost reference built from the old module's functions."""
    grain = fr.GrainVoxels.from_particle(p)
    cp = np.asarray(rel_points) + p.centroid
    snapped = fr.snap_to_grain(grain, cp)
    cost = np.where(grain.mask, 1.001, np.inf)
    sheets, paths, couples = [], [], []
    for i, j in fr.couple_contacts(np.asarray(forces), fraction=coupling_fraction):
        path, total = fr.shortest_path(cost, snapped[i], snapped[j])
        sheets.append(fr.fracture_sheet(grain, path, np.ones(grain.n_voxels), cost, ends=cp[[i, j]],
                                        n_angles=n_angles))
        paths.append(fr.Path(voxels=path + grain.lo, points=grain.to_grid(path), cost=total))
        couples.append((i, j))
    return _Legacy(tuple(sheets), tuple(paths), tuple(couples))


def plane_rms(sheet, h):
    x = sheet.surface()[sheet.inside]
    m = x.mean(axis=0)
    _, _, vt = np.linalg.svd(x - m)
    return float(np.sqrt(np.mean(((x - m) @ vt[2]) ** 2)) / h)


def chord_deviation(points, h):
    a, b = points[0], points[-1]
    e = (b - a) / np.linalg.norm(b - a)
    r = points - a
    return float(np.linalg.norm(r - np.outer(r @ e, e), axis=1).max() / h)


def cost_of(p, rel_points, forces, radius=RADIUS):
    """(grain, S, C) on the grain's voxels for these loads, as the installed version builds them."""
    grain = fr.GrainVoxels.from_particle(p)
    cp = np.asarray(rel_points) + p.centroid
    if NEW_API:
        loads = fr.Loads.inside(grain, cp, forces, np.full(len(cp), radius))
        s = fr.boussinesq_field(grain.points, loads.points, loads.forces, radii=loads.radii)
        c = fr.stress_cost(s)
    else:
        s = fr.boussinesq_field(grain.points, cp, forces, min_distance=p.voxel_size)
        c = fr.stress_cost(s)
    return grain, s, c


def fragment_labels(p, res):
    lab = np.zeros(p.mask.shape, dtype=np.int64)
    for k, f in enumerate(res.fragments, start=1):
        idx = np.rint((f.particle.voxel_centres("grid") - p.field_origin) / p.voxel_size).astype(np.int64)
        lab[tuple(idx.T)] = k
    return lab


def contrast(size=48):
    p = demo_particle(size)
    h = p.voxel_size
    top, bot = extreme(p, DEMO_DIRS[0]), extreme(p, -DEMO_DIRS[0])
    e = (bot - top) / np.linalg.norm(bot - top)
    pts, forces = np.array([top, bot]), np.array([80.0 * e, -80.0 * e])
    grain, s, c = cost_of(p, pts, forces)
    mid = 0.5 * (top + bot) + p.centroid
    s_mid = s[int(np.argmin(np.linalg.norm(grain.points - mid, axis=1)))]
    res = brk(p, pts, forces, n_angles=24)
    uni = brk(p, pts, forces, n_angles=24, uniform=True)
    side_s = res.sheets[0].side(grain.points)
    side_u = uni.sheets[0].side(grain.points)
    d = float(np.mean(side_s != side_u))
    print(f"1. contrast, demo grain at {size} voxels, two opposite 80 N loads ({p.n_voxels} voxels)")
    print(f"   C > 0.9: {np.mean(c > 0.9):.2%}   C > 0.99: {np.mean(c > 0.99):.2%}   "
          f"S(mid-span)/S_max: {s_mid / s.max():.3%}")
    print(f"   path: largest distance from the chord {chord_deviation(res.paths[0].points, h):.2f} voxels "
          f"(uniform cost {chord_deviation(uni.paths[0].points, h):.2f})")
    print(f"   sheet: rms from its plane {plane_rms(res.sheets[0], h):.2f} voxels "
          f"(uniform cost {plane_rms(uni.sheets[0], h):.2f}); voxels on another side than with the uniform "
          f"cost: {min(d, 1 - d):.1%}")


def lateral(sizes=(32, 48), fractions=(0.0, 0.25, 0.45, 0.65)):
    print("2. lateral load: sphere, polar loads ±1 N along z, a lateral load at +y pushing −y; "
          "displacement toward it (voxels)")
    print(f"   {'size':>4} {'lateral':>8} {'path mean':>10} {'path max':>9} {'sheet':>7} {'sheet free':>11}")
    for d in sizes:
        p = ImageParticle.from_mask(grains.sphere(d), D / d, density=2650.0)
        h = p.voxel_size
        r = 0.5 * D
        uni = brk(p, [(0, 0, r), (0, 0, -r)], [(0, 0, -1.0), (0, 0, 1.0)], n_angles=1, uniform=True, coupling_fraction=0.7)
        grain = fr.GrainVoxels.from_particle(p)

        def toward(sheet):
            """Mean grid-frame y of the sheet's inside part (the lateral load is at +y)."""
            x = sheet.surface()[sheet.inside] - p.centroid
            return float(np.mean(x[:, 1]))

        y_uni = toward(uni.sheets[0])
        for fl in fractions:
            pts = [(0, 0, r), (0, 0, -r), (0, r, 0)]
            forces = [(0, 0, -1.0), (0, 0, 1.0), (0, -fl, 0)]
            res = brk(p, pts, forces, n_angles=1, coupling_fraction=0.7)
            free = brk(p, pts, forces, n_angles=24, coupling_fraction=0.7)
            py = (res.paths[0].points - p.centroid)[:, 1]
            lat = np.array([0, r, 0]) + p.centroid
            loc = free.sheets[0].local(lat[None])[0]
            gap = abs(loc[2] - free.sheets[0].height_at(loc[0], loc[1])) / h
            print(f"   {d:>4} {fl:>8.0%} {py.mean() / h:>10.2f} {py.max() / h:>9.2f} "
                  f"{(toward(res.sheets[0]) - y_uni) / h:>7.2f} {gap:>11.2f}")
    print("   (sheet free: distance from the lateral load to the sheet when its orientation is searched, voxels)")
    del grain


def three_loads(size=48):
    p = demo_particle(size)
    h = p.voxel_size
    pts = np.array([extreme(p, d) for d in DEMO_DIRS])
    res = brk(p, pts, DEMO_FORCES)
    uni = brk(p, pts, DEMO_FORCES, uniform=True)
    rs = ", ".join(f"{plane_rms(s, h):.2f}" for s in res.sheets)
    ru = ", ".join(f"{plane_rms(s, h):.2f}" for s in uni.sheets)
    print(f"3. three loads, demo grain at {size} voxels: sheets' rms from their planes {rs} voxels "
          f"(uniform cost {ru})")


def resolution(sizes):
    sizes = sorted(sizes)
    fine = demo_particle(sizes[-1])
    pts = np.array([extreme(fine, d) for d in DEMO_DIRS])  # physical, about the centroid
    runs = {}
    for n in sizes:
        p = fine if n == sizes[-1] else demo_particle(n)
        res = brk(p, pts, DEMO_FORCES, min_fragment_voxels=max(1, int(np.ceil(MIN_FRACTION * p.n_voxels))))
        grain, s, _ = cost_of(p, pts, DEMO_FORCES)
        runs[n] = (p, res, fragment_labels(p, res), float(s.max()))
    pf, rf, lf, _ = runs[sizes[-1]]
    fine_idx = np.argwhere(lf > 0)
    fine_rel = pf.field_origin + pf.voxel_size * fine_idx - pf.centroid
    fine_lab = lf[tuple(fine_idx.T)]
    print(f"4. resolution: demo grain, three loads at the same physical points, patch radius {RADIUS * 1e6:.0f} µm")
    print(f"   {'size':>4} {'pieces':>6} {'volume fractions':>26} {'IoU vs finest':>24} {'S_max (Pa)':>11}")
    for n in sizes:
        p, res, lab, smax = runs[n]
        frac = sorted((f.n_voxels / p.n_voxels for f in res.fragments), reverse=True)
        idx = np.rint((fine_rel + p.centroid - p.field_origin) / p.voxel_size).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < lab.shape), axis=1)
        coarse = np.zeros(len(idx), dtype=np.int64)
        coarse[ok] = lab[tuple(idx[ok].T)]
        both = coarse > 0
        ious = []
        for k in range(1, len(rf.fragments) + 1):
            a = (fine_lab == k) & both
            best = 0.0
            for m in range(1, len(res.fragments) + 1):
                b = (coarse == m) & both
                union = np.sum(a | b)
                best = max(best, np.sum(a & b) / union if union else 0.0)
            ious.append(best)
        ious = sorted(ious, key=lambda x: -x)
        print(f"   {n:>4} {len(res.fragments):>6} {' / '.join(f'{x:.3f}' for x in frac):>26} "
              f"{' / '.join(f'{x:.3f}' for x in ious):>24} {smax:>11.3g}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[32, 48, 96])
    ap.add_argument("--only", choices=["contrast", "lateral", "three", "resolution"], default=None)
    args = ap.parse_args(argv)
    print(f"(package: {'patch radii' if NEW_API else 'one-voxel clipping'}, "
          f"{'cost option' if HAS_COST else 'no cost option'})")
    if args.only in (None, "contrast"):
        contrast()
    if args.only in (None, "lateral"):
        lateral()
    if args.only in (None, "three"):
        three_loads()
    if args.only in (None, "resolution"):
        resolution(args.sizes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
