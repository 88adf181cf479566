"""What a body at the comminution limit costs (issue 21, item 4): its nodes, its contact's step time, its critical step;
and a pack with ten times more fine bodies than grains, per step, against the grains alone.

Run with Debian's interpreter from the repository root::

    /usr/bin/python3 benchmarks/bench_small_bodies.py

A 0.75 mm sphere at 48 voxels (the paper's grain) against the body at the default
comminution limit, 0.5 % of its volume (d = 0.75 mm × 0.005^(1/3) = 128 µm), made as
breakage makes it: the cap of the grain cut at that volume and re-sampled to
:data:`~idem_yade.breakage.resample.RESAMPLE_VOXELS` voxels across
(:func:`idem_yade.breakage.resample.resample_piece`). Each is pressed onto a wall by a
tenth of the grain's voxel (1.6 µm), on the grain's outer surface (its top) and the contact computed (``ContactModel.compute``, per-area
stiffness, Table 1's K); the timings alternate the two bodies in one process and give
the median of each and their ratio. The critical step is the contact's own
``sqrt(m* / Σ k)``. Nothing is asserted; times are of this machine.

The pack (``--pack``, or by default after the single bodies): 27 grains (0.75 mm
spheres at :data:`PACK_VOXELS` voxels) on a cubic lattice, each touching its neighbours
by 0.5 µm, in a box of six walls, and 270 fine bodies at the default comminution limit
(d = 128 µm, :func:`idem_yade.breakage.fines.fine_body`, the bodies breakage makes) put
at random in the voids, each touching a grain by 0.5 µm. Both scenes step in the
standalone engine (``Engine.step``, contacts and motion, no gravity); the timings alternate
the two in one process, blocks of :data:`PACK_STEPS` steps, and give the median per step
and the ratio.
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from idem_yade.breakage import fines as fn  # noqa: E402
from idem_yade.breakage import resample as rs  # noqa: E402
from idem_yade.breakage.fracture import GrainVoxels  # noqa: E402
from idem_yade.mechanics.contact import ContactModel, ContactParams  # noqa: E402
from idem_yade.mechanics.integrator import Engine  # noqa: E402
from idem_yade.mechanics.scene import Material, Scene  # noqa: E402
from idem_yade.particles import grains  # noqa: E402
from idem_yade.particles.frames import matrix_to_quat  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402

D = 0.75e-3
VOXELS = 48
FRACTION = 0.005
PACK_VOXELS = 20
PACK_SIDE = 3
PACK_FINES = 10  # fine bodies per grain
PACK_STEPS = 20


def limit_body(parent):
    """The cap of ``parent`` of volume FRACTION × its own, re-sampled to RESAMPLE_VOXELS across."""
    grain = GrainVoxels.from_particle(parent)
    h = parent.voxel_size
    order = np.argsort(-grain.points[:, 2])
    n = int(math.ceil(FRACTION * grain.points.shape[0]))
    piece = np.zeros(grain.mask.shape, bool)
    piece[tuple(grain.index[order[:n]].T)] = True
    idx = np.argwhere(piece)
    lo, hi = idx.min(axis=0), idx.max(axis=0) + 1
    crop = piece[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    k = rs.resample_factor(n)
    return rs.resample_piece(parent, crop, grain.origin + h * lo, factor=k, mass=parent.density * n * h**3), n, k


def on_wall(p, depth):
    """The contact model and ``compute`` arguments of ``p`` pressed ``depth`` (m) onto a wall, the grain's top (grid +z) down."""
    model = ContactModel(ContactParams(kn=7e6, mu=0.4, stiffness="per_area"))
    model.add_body(0, p)
    model.add_wall(1, (0.0, 0.0, 1.0))
    rot = np.diag([1.0, -1.0, -1.0]) @ p.axes  # body → grid → world, grid +z turned down
    pos = np.array([[0.0, 0.0, -(p.nodes @ rot.T)[:, 2].min() - depth]])
    args = (model.ids, pos, matrix_to_quat(rot)[None], np.zeros((1, 3)), np.zeros((1, 3)),
            np.zeros((1, 3)), np.zeros((1, 3)), 1e-9)
    return model, args


def main():
    big = ImageParticle.from_mask(grains.sphere(VOXELS), D / VOXELS, density=2650.0, node_spacing=31.25e-6)
    small, n, k = limit_body(big)
    depth = 0.1 * big.voxel_size  # the same overlap for both, m
    cases = {"grain": on_wall(big, depth), "limit body": on_wall(small, depth)}
    for model, args in cases.values():
        model.compute(*args, want_details=True)  # compile
    times = {name: [] for name in cases}
    for _ in range(200):
        for name, (model, args) in cases.items():
            t = time.perf_counter()
            model.compute(*args, want_details=False)
            times[name].append(time.perf_counter() - t)
    print(f"grain: d = {big.equivalent_diameter * 1e6:.0f} µm, {VOXELS} voxels, {big.nodes.shape[0]} nodes; limit body: "
          f"{n} voxels of the grain re-sampled {k}× finer, d = {small.equivalent_diameter * 1e6:.0f} µm, "
          f"{small.equivalent_diameter / small.voxel_size:.1f} voxels across, {small.nodes.shape[0]} nodes, "
          f"mass {small.mass / big.mass:.4f} of the grain's")
    med = {}
    for name, (model, args) in cases.items():
        res = model.compute(*args, want_details=True)
        med[name] = float(np.median(times[name]))
        print(f"  {name:10s}: contact on a wall {med[name] * 1e6:7.1f} µs/step (median of 200), "
              f"{res.n_contact_nodes} nodes in contact, critical step {res.dt_critical * 1e9:.3g} ns")
    print(f"  step-time ratio limit body / grain: {med['limit body'] / med['grain']:.2f}")


def pack_scenes(seed=1):
    """``(grains alone, grains + fine bodies)``: two :class:`Scene` of the pack benchmark."""
    h = D / PACK_VOXELS
    grain = ImageParticle.from_mask(grains.sphere(PACK_VOXELS), h, density=2650.0, node_spacing=2 * h)
    r_g = float(np.max(np.linalg.norm(grain.nodes, axis=1)))
    a = 2.0 * r_g - 0.5e-6  # lattice spacing: neighbours touch by 0.5 µm
    centres = np.array([[i, j, k] for i in range(PACK_SIDE) for j in range(PACK_SIDE) for k in range(PACK_SIDE)],
                       dtype=np.float64) * a
    d_lim = D * FRACTION ** (1.0 / 3.0)
    rng = np.random.default_rng(seed)
    fines = []
    lo, hi = centres.min(axis=0) - r_g, centres.max(axis=0) + r_g
    while len(fines) < PACK_FINES * len(centres):
        chip = fn.Chip(n_voxels=1, volume=math.pi / 6 * d_lim**3, mass=2650.0 * math.pi / 6 * d_lim**3,
                       centroid=np.zeros(3), vel=np.zeros(3), angvel=np.zeros(3), place=np.zeros(3),
                       place_grid=np.zeros(3), grid_rotation=np.eye(3), radius=d_lim / 2, at_centroid=True)
        body = fn.fine_body(chip)
        r_f = body.bounding_radius
        # a random direction from a random grain, touching it by 0.5 µm
        g = centres[rng.integers(len(centres))]
        u = rng.normal(size=3)
        p = g + u / np.linalg.norm(u) * (r_g + r_f - 0.5e-6)
        if np.any(p - r_f < lo) or np.any(p + r_f > hi):
            continue
        dg = np.linalg.norm(centres - p, axis=1)
        if np.sum(dg < r_g + r_f - 0.5e-6 - 1e-9) > 0 or any(np.linalg.norm(q - p) < 2 * r_f for q, _ in fines):
            continue
        fines.append((p, body))
    scenes = []
    for with_fines in (False, True):
        sc = Scene(material=Material(mu=0.4), dt=1e-9, damping=0.5)
        for c in centres:
            sc.add_body(grain, pos=c, meta={"parent": -1, "original": 0})
        if with_fines:
            for p, body in fines:
                sc.add_body(body, pos=p, meta={"parent": 0, "original": 0, "kind": fn.FINE_KIND})
        for axis in range(3):
            for side, sign in ((lo, 1.0), (hi, -1.0)):
                n = np.zeros(3)
                n[axis] = sign
                sc.add_wall(tuple(side * np.abs(n) + (lo + hi) / 2 * (1 - np.abs(n))), tuple(n))
        scenes.append(sc)
    return scenes, grain, fines


def pack():
    """Per-step cost of the pack with 10× fine bodies against the grains alone (alternating blocks)."""
    (alone, mixed), grain, fines = pack_scenes()
    engines = {"grains": Engine(alone, allow_overlap=True), "grains + fines": Engine(mixed, allow_overlap=True)}
    for eng in engines.values():
        eng.step(PACK_STEPS)  # compile and settle the pair lists
    times = {k: [] for k in engines}
    for _ in range(15):
        for name, eng in engines.items():
            t = time.perf_counter()
            eng.step(PACK_STEPS)
            times[name].append((time.perf_counter() - t) / PACK_STEPS)
    body = fines[0][1]
    print(f"pack: {len(alone.bodies)} grains ({PACK_VOXELS} voxels, {grain.nodes.shape[0]} nodes each) and "
          f"{len(fines)} fine bodies (d = {2 * body.bounding_radius * 1e6:.0f} µm, {body.nodes.shape[0]} nodes each)")
    med = {k: float(np.median(v)) for k, v in times.items()}
    for name, eng in engines.items():
        print(f"  {name:15s}: {med[name] * 1e3:7.2f} ms/step (median of 15 blocks of {PACK_STEPS}), "
              f"step in force {eng.dt * 1e9:.3g} ns, critical-step bound (every node in contact) "
              f"{eng.critical_timestep() * 1e9:.3g} ns")
    print(f"  step-time ratio grains + fines / grains: {med['grains + fines'] / med['grains']:.2f}")


if __name__ == "__main__":
    if "--pack" not in sys.argv:
        main()
    pack()
