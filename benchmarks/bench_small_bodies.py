"""What a body at the comminution limit costs (issue 21, item 4): its nodes, its contact's step time, its critical step.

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
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from idem_yade.breakage import resample as rs  # noqa: E402
from idem_yade.breakage.fracture import GrainVoxels  # noqa: E402
from idem_yade.mechanics.contact import ContactModel, ContactParams  # noqa: E402
from idem_yade.particles import grains  # noqa: E402
from idem_yade.particles.frames import matrix_to_quat  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402

D = 0.75e-3
VOXELS = 48
FRACTION = 0.005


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


if __name__ == "__main__":
    main()
