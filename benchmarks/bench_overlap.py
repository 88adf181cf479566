"""Contacts at the overlaps where grains break (issue 27): the force at 1–3 µm against the area law.

Run with Debian's interpreter from the repository root (or any checkout of the project)::

    /usr/bin/python3 benchmarks/bench_overlap.py [--orientations 16] [--no-collisions] [--cost]

With Table 1's stiffness (K / a_ref = 9.25e15 N/m³) a 0.75 mm grain carries its breaking
load (25–55 N) at 1.5–2.5 µm of overlap, about 0.1 voxel at 48 voxels, so that is where the
contact law must hold. The contact model alone (no integration) is evaluated at fixed
poses, each over ``--orientations`` random orientations (seed 0):

1. a sphere between two plates, 2 µm deep at each, against the area law of a sphere on
   a plane, ``F = (K / a_ref) π R δ²`` (R the mean radius of the particle's own surface);
   at 48 voxels, at node spacings of 1, 2 and 4 voxels, and at 96 voxels;
2. the spread over orientations (sd / mean) of the same force;
3. an angular grain between plates (2 µm from the extreme of its own surface at each
   plate) at 48 and 96 voxels;
4. two spheres pressed 2 and 10 µm into each other, against ``(K / a_ref) π R Δ² / 2``;
5. the gradient |∇D| of the field the contacts read, at the surface nodes;
6. (unless ``--no-collisions``) frictionless, undamped head-on collisions of two grains at
   0.5 and 5 m/s (48 voxels, leapfrog at 1 ns, 4 orientations): the relative change of
   kinetic energy (translation + rotation) over the collision, the share of it that ends as
   spin, and the normal restitution of the centroids' velocity.

7. (``--cost``, after issue 27 only) the cost of a contact step with the re-distanced
   field against the smoothed field, alternating A/B in one process on
   ``bench_contact.py``'s stack of three angular grains drifting for 300 steps, with and
   without temporal culling: best µs per step of each and the node queries per step
   (the re-distanced field's Lipschitz bound is larger, so fewer clusters are rejected).

The targets (issue 27, item 3) are printed beside the numbers. The script runs on any
commit that has ``idem_yade.mechanics.contact`` (main ac961fa and later), so the same
table can be taken before and after a change. About 2–4 minutes on the shared 2-core
machine (plus numba's first compilation).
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

from idem_yade.particles import grains  # noqa: E402
from idem_yade.particles.frames import random_quat  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402
from idem_yade.mechanics.contact import REFERENCE_NODE_AREA, ContactModel, ContactParams  # noqa: E402
from idem_yade.mechanics.integrator import integrate  # noqa: E402

D_GRAIN = 0.75e-3  # m, the paper's grain
DENSITY = 2650.0  # kg/m³
K_AREA = 7e6 / REFERENCE_NODE_AREA  # N/m³, Table 1's K per reference node area
DEPTH = 2e-6  # m, overlap at each plate


def sphere(voxels, spacing_vox=2):
    h = D_GRAIN / voxels
    return ImageParticle.from_mask(grains.sphere(voxels), h, density=DENSITY, node_spacing=spacing_vox * h)


def angular(voxels, seed=1):
    h = D_GRAIN / voxels
    mask = grains.angular_grain(voxels, angularity=0.6, elongation=1.3, seed=seed)
    return ImageParticle.from_mask(mask, h, density=DENSITY)


def mean_radius(p):
    verts, _ = p.surface_mesh("body")
    return float(np.linalg.norm(verts, axis=1).mean())


def _rot(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def between_plates(p, quats, depth, *, extreme=False):
    """Top-plate force (N) per orientation with the plates ``depth`` into the grain at each side.

    ``extreme=False``: the surface is the sphere of the mean radius (for spheres);
    True: each plate sits ``depth`` inside the extreme of the particle's own surface mesh.
    """
    model = ContactModel(ContactParams(mu=0.0))
    model.add_body(0, p)
    model.add_wall(1, (0.0, 0.0, 1.0))
    model.add_wall(2, (0.0, 0.0, -1.0))
    zero = np.zeros((1, 3))
    verts, _ = p.surface_mesh("body")
    r = mean_radius(p)
    out = np.zeros(len(quats))
    for a, q in enumerate(quats):
        if extreme:
            z = verts @ _rot(q)[2]
            lo, hi = z.min() + depth, z.max() - depth
        else:
            lo, hi = -r + depth, r - depth
        walls = np.array([[0.0, 0.0, lo], [0.0, 0.0, hi]])
        res = model.compute(model.ids, np.zeros((1, 3)), q[None], zero, zero, walls, np.zeros((2, 3)), 1e-9)
        out[a] = res.wall_force[1, 2]
    return out


def sphere_pair(p, quats_a, quats_b, overlap):
    """Force (N) along the line of centres of two copies of sphere ``p`` pressed ``overlap`` into each other."""
    model = ContactModel(ContactParams(mu=0.0))
    model.add_body(0, p)
    model.add_body(1, p)
    r = mean_radius(p)
    zero = np.zeros((2, 3))
    out = np.zeros(len(quats_a))
    for a in range(len(quats_a)):
        pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0 * r - overlap]])
        res = model.compute(model.ids, pos, np.stack([quats_a[a], quats_b[a]]), zero, zero, None, None, 1e-9)
        out[a] = res.force[1, 2]
    return out


def contact_gradient(p):
    """|∇D| at the surface nodes of the field the contact model reads (mean, sd)."""
    try:
        from idem_yade.particles.field import redistance
        field = redistance(p.field, p.voxel_size)
    except ImportError:  # before issue 27: the contacts read the smoothed field itself
        field = p.field
    from idem_yade.particles.field import trilinear
    _, g = trilinear(field, p.field_origin, p.voxel_size, p.body_to_grid(p.nodes))
    gn = np.linalg.norm(g, axis=1)
    return float(gn.mean()), float(gn.std())


def collide(ps, speed, seed, dt=1e-9):
    """One frictionless undamped head-on collision along x; returns (ΔKE/KE, spin KE/KE, restitution)."""
    rng = np.random.default_rng(seed)
    model = ContactModel(ContactParams(mu=0.0, ks=0.0))
    for k, p in enumerate(ps):
        model.add_body(k, p)
    quat = random_quat(rng, 2)
    zero = np.zeros((2, 3))
    lo, hi = 0.0, ps[0].bounding_radius + ps[1].bounding_radius
    for _ in range(40):  # the touching distance, by bisection
        mid = 0.5 * (lo + hi)
        res = model.compute(model.ids, np.array([[0.0, 0, 0], [mid, 0, 0]]), quat, zero, zero, None, None, dt)
        lo, hi = (mid, hi) if res.n_contact_nodes > 0 else (lo, mid)
    model.reset_history()
    pos = np.array([[0.0, 0, 0], [hi + 0.05e-6, 0, 0]])
    vel = np.array([[speed / 2, 0, 0], [-speed / 2, 0, 0]])
    angvel = np.zeros((2, 3))
    angmom = np.zeros((2, 3))
    m = np.array([p.mass for p in ps])
    inertia = np.array([p.inertia for p in ps])
    fixed = np.zeros(2, dtype=bool)
    ke0 = 0.5 * np.sum(m[:, None] * vel**2)
    seen = False
    for _ in range(10**6):
        res = model.compute(model.ids, pos, quat, vel, angvel, None, None, dt)
        if res.n_contact_nodes:
            seen = True
        elif seen:
            break
        integrate(pos, quat, vel, angvel, angmom, 1.0 / m, inertia, fixed, np.ascontiguousarray(res.force),
                  np.ascontiguousarray(res.torque), np.zeros(3), 0.0, dt)
    ke_t = 0.5 * np.sum(m[:, None] * vel**2)
    ke_r = 0.5 * np.sum(angmom * angvel)
    return (ke_t + ke_r) / ke0 - 1.0, ke_r / ke0, (vel[1, 0] - vel[0, 0]) / speed


def cost_ab(rounds=6, steps=300):
    """Rows (culling, µs before, µs after, queries before, queries after): the contact step on the
    smoothed field (before) and on the re-distanced one (after), alternating, best of ``rounds``."""
    import bench_contact
    from idem_yade.mechanics import _contact_pairs

    real = _contact_pairs.redistance
    parts, pos, quats, top = bench_contact.build_stack(0)
    walls = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, top]])
    rng = np.random.default_rng(0)
    vel = rng.normal(scale=0.05, size=(3, 3))
    angvel = rng.normal(scale=50.0, size=(3, 3))

    def model(after, culling):
        _contact_pairs.redistance = real if after else (lambda f, h: np.asarray(f, dtype=np.float64))
        try:
            m = ContactModel(ContactParams(), temporal_culling=culling)
            for k, p in enumerate(parts):
                m.add_body(k, p)
            m.add_wall(10, (0.0, 0.0, 1.0))
            m.add_wall(11, (0.0, 0.0, -1.0))
        finally:
            _contact_pairs.redistance = real
        return m

    out = []
    for culling in (True, False):
        models = {"before": model(False, culling), "after": model(True, culling)}
        best = dict.fromkeys(models, math.inf)
        queries = {}
        for _ in range(rounds):
            for key, m in models.items():
                p = pos.copy()
                nq = 0
                t = time.perf_counter()
                for _ in range(steps):
                    p = p + vel * 1e-9
                    nq += m.compute(m.ids, p, quats, vel, angvel, walls, np.zeros((2, 3)), 1e-9).n_queries
                best[key] = min(best[key], (time.perf_counter() - t) / steps * 1e6)
                queries[key] = nq / steps
        out.append((culling, best["before"], best["after"], queries["before"], queries["after"]))
    return out


def row(name, value, target=""):
    print(f"  {name:58s} {value:>22s}   {target}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--orientations", type=int, default=16)
    ap.add_argument("--no-collisions", action="store_true")
    ap.add_argument("--cost", action="store_true", help="also the A/B cost of a contact step (after issue 27)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    quats = random_quat(np.random.default_rng(0), args.orientations)
    quats_b = random_quat(np.random.default_rng(1), args.orientations)
    print(f"contacts at {DEPTH * 1e6:.0f} µm per plate, {args.orientations} orientations, K/a_ref = {K_AREA:.3g} N/m³")

    print("1-2. sphere (0.75 mm) between plates: mean force / area law, sd/mean over orientations")
    s48 = {s: sphere(48, s) for s in (1, 2, 4)}
    s96 = sphere(96, 2)
    f = {}
    for key, p in [((48, 1), s48[1]), ((48, 2), s48[2]), ((48, 4), s48[4]), ((96, 2), s96)]:
        r = mean_radius(p)
        forces = between_plates(p, quats, DEPTH)
        law = K_AREA * math.pi * r * DEPTH**2
        f[key] = forces.mean()
        row(f"{key[0]} voxels, spacing {key[1]}: F / law (law {law:.2f} N)", f"{forces.mean() / law:.3f}",
            "within 10 %" if key == (48, 2) else "")
        row(f"{key[0]} voxels, spacing {key[1]}: sd / mean", f"{forces.std() / forces.mean():.3f}", "<= 0.15")
    spread = max(f[(48, s)] for s in (1, 2, 4)) / min(f[(48, s)] for s in (1, 2, 4))
    row("48 voxels: max/min over spacings 1/2/4", f"{spread:.3f}", "<= 1.10")
    row("96 / 48 voxels (spacing 2)", f"{f[(96, 2)] / f[(48, 2)]:.3f}", "within 10 %")

    print("3. angular grain between plates, 2 µm inside the extremes of its surface")
    fa = {}
    for vox in (48, 96):
        forces = between_plates(angular(vox), quats, DEPTH, extreme=True)
        fa[vox] = forces.mean()
        row(f"{vox} voxels: mean force (N), sd/mean", f"{forces.mean():.2f}, {forces.std() / forces.mean():.3f}")
    row("angular 96 / 48 voxels", f"{fa[96] / fa[48]:.3f}", "within 10 %")

    print("4. two spheres pressed into each other: force / pair area law (K/a_ref) π R Δ² / 2")
    for vox in (48, 96):
        p = s48[2] if vox == 48 else s96
        r = mean_radius(p)
        for overlap in (2e-6, 10e-6):
            forces = sphere_pair(p, quats, quats_b, overlap)
            law = K_AREA * math.pi * r * overlap**2 / 2.0
            row(f"{vox} voxels, Δ = {overlap * 1e6:.0f} µm: F / law, sd/mean",
                f"{forces.mean() / law:.3f}, {forces.std() / forces.mean():.3f}",
                "within 5 %" if overlap == 10e-6 else "")

    print("5. |∇D| of the contact field at the surface nodes (mean, sd)")
    for name, p in (("sphere 48", s48[2]), ("sphere 96", s96)):
        g, sd = contact_gradient(p)
        row(name, f"{g:.4f}, {sd:.4f}", "1 within 2 %")

    if not args.no_collisions:
        print("6. frictionless undamped collisions (48 voxels, dt = 1 ns, 4 orientations): max |ΔKE|/KE, "
              "mean spin KE/KE, mean restitution")
        pairs = {"sphere-sphere": [sphere(48), sphere(48)], "angular-angular": [angular(48, 1), angular(48, 2)]}
        for name, ps in pairs.items():
            for speed in (0.5, 5.0):
                a = np.array([collide(ps, speed, seed) for seed in range(4)])
                row(f"{name} at {speed} m/s", f"{np.abs(a[:, 0]).max():.1e}, {a[:, 1].mean():.3f}, {a[:, 2].mean():.3f}",
                    "|ΔKE|/KE <= 1e-5")
    if args.cost:
        print("7. cost of a contact step, smoothed field (before) / re-distanced field (after), A/B alternating")
        for culling, tb, ta, qb, qa in cost_ab():
            row(f"temporal culling {'on' if culling else 'off'}: µs/step, after/before",
                f"{tb:.1f} / {ta:.1f}, {ta / tb:.3f}")
            row(f"temporal culling {'on' if culling else 'off'}: node queries/step", f"{qb:.0f} / {qa:.0f}")
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
