"""LevelSet shapes of grains and fragments: YADE's own mass properties, against our replica and the voxels.

Breaks the fracture demo's grain (24 voxels: three fragments) and cuts a 16-voxel grain by
random planes (six halves), builds each piece's LevelSet with ``level_set_shape`` and
records what YADE computes for it (``LevelSet.volume/center/inertia``, i.e. its
``init()``, the check that prints "<ERROR> ... local frame is non-inertial") beside our
replica of that computation. Also records the non-diagonality the pieces would have had
with the LevelSet made from the smoothed field, as before (the cause of that error).

Run: yade -n -x tests/yade_cases/case_levelset.py OUT.json
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402  (puts the repository root on sys.path)

import math  # noqa: E402

import numpy as np  # noqa: E402

from idem_yade.hosts import _yade_bodies, yade_host as yh  # noqa: E402
from idem_yade.particles import grains  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402
from idem_yade.results.fracture_demo import demo_breakage  # noqa: E402

parent, res, _, _ = demo_breakage(size=24, voxel_size=0.75e-3 / 24)
pieces = [("demo parent", parent)] + [(f"demo fragment {k}", f.particle) for k, f in enumerate(res.fragments)]
d_vox = 16
h = 0.75e-3 / d_vox
grain = ImageParticle.from_mask(grains.angular_grain(d_vox, angularity=0.7, elongation=1.3, seed=1), h, density=2650.0)
idx = np.argwhere(grain.mask)
rng = np.random.default_rng(4)
while len(pieces) < 4 + 6:
    n = rng.normal(size=3)
    side = (idx - idx.mean(axis=0)) @ (n / np.linalg.norm(n)) > rng.uniform(-0.3, 0.3) * d_vox / 2
    if min(side.sum(), (~side).sum()) < 200:
        continue
    for part in (side, ~side):
        m = np.zeros_like(grain.mask)
        m[tuple(idx[part].T)] = True
        pieces.append((f"half {len(pieces) - 4}", ImageParticle.from_mask(
            m, h, density=2650.0, origin=grain.field_origin, largest_component=True, parent=grain)))

rows = []
for name, p in pieces:
    ls = yh.level_set_shape(p)
    spacing = ls.lsGrid.spacing
    vol, centre, inertia, ratio = yh.levelset_mass_properties(np.array(ls.distField), spacing)
    # the former construction: the smoothed field D resampled at the voxel spacing
    extent = np.abs(p.voxel_centres("body")).max(axis=0) + 0.5 * math.sqrt(3.0) * p.voxel_size
    phi_smooth, _ = _yade_bodies._resample_minus_d(p, p.field, p.field_origin, p.voxel_size, p.voxel_size, extent, 2.0)
    smooth = yh.levelset_mass_properties(phi_smooth, p.voxel_size)
    rows.append(dict(
        name=name, n_voxels=int(p.n_voxels), voxel_size=p.voxel_size, spacing=spacing, volume=p.volume,
        yade_volume=ls.volume(), yade_center=list(ls.center()), yade_inertia=list(ls.inertia()),
        replica_volume=vol, replica_center=centre.tolist(), replica_inertia=np.diag(inertia).tolist(),
        nondiagonality=ratio, smoothed_nondiagonality=smooth[3], smoothed_volume=smooth[0],
    ))
_common.write({"pieces": rows, "limit": yh.YADE_NONDIAGONAL_LIMIT})
