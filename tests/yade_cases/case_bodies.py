"""ImageParticles as YADE bodies: LevelSet shape, mass properties, placement, angular momentum, mask, walls.

Run: yade -n -x tests/yade_cases/case_bodies.py OUT.json
"""

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402  (puts the repository root on sys.path)

import numpy as np  # noqa: E402
import yade  # noqa: E402
from yade import O, Vector3  # noqa: E402

from idem_yade.particles import grains  # noqa: E402
from idem_yade.particles.frames import quat_from_axis_angle, quat_to_matrix  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402
from idem_yade.hosts.yade_host import level_set_shape, particle_body, wall_body  # noqa: E402

res = {}
d_vox = 16
h = 0.75e-3 / d_vox
p = ImageParticle.from_mask(grains.angular_grain(d_vox, angularity=0.6, elongation=1.3, seed=3), h, density=2650.0)
res["voxel_size"] = h
res["n_nodes"] = p.n_nodes

# ---- LevelSet shape: centred, principal-aligned, our nodes, minus the voxels' signed distance
level_set_shape(p)  # warm-up (numba)
t = time.perf_counter()
ls = level_set_shape(p)
res["ls_seconds_16"] = time.perf_counter() - t
g = ls.lsGrid
res["grid_min"] = list(g.min)
res["grid_max"] = list(g.max())
res["grid_nGP"] = list(g.nGP)
res["ls_n_nodes"] = len(ls.surfNodes)
res["ls_nodes_max_diff"] = float(np.abs(np.array([list(v) for v in ls.surfNodes]) - p.nodes).max())
dist = np.array([ls.distance(Vector3(*n)) for n in p.nodes.tolist()])
res["ls_distance_at_nodes_max"] = float(np.abs(dist).max())
res["ls_distance_at_centroid"] = ls.distance(Vector3(0, 0, 0))
# sign and frame: our D at body points vs YADE's distance there (YADE: negative inside)
rng = np.random.default_rng(0)
pts = rng.uniform(0.9 * np.array(list(g.min)), 0.9 * np.array(list(g.max())), size=(400, 3))
ours, _ = p.distance(pts)
keep = ours > -1e29  # inside our field's box
yd = np.array([ls.distance(Vector3(*q)) for q in pts[keep].tolist()])
res["ls_vs_minus_D_n"] = int(keep.sum())
res["ls_vs_minus_D_max"] = float(np.abs(yd + ours[keep]).max())
# YADE's own mass properties of the shape: the voxels' volume, the body frame principal
res["ls_volume_ratio"] = ls.volume() / p.volume
res["ls_inertia_ratio"] = (np.array(list(ls.inertia())) * p.density / p.inertia).tolist()
res["ls_spacing"] = ls.lsGrid.spacing
p48 = ImageParticle.from_mask(grains.angular_grain(48, angularity=0.6, elongation=1.3, seed=3), 0.75e-3 / 48, density=2650.0)
t = time.perf_counter()
ls48 = level_set_shape(p48)
res["ls_seconds_48"] = time.perf_counter() - t
res["ls_grid_48"] = list(ls48.lsGrid.nGP)

# ---- bodies: mass, inertia, placement, angMom
q0 = quat_from_axis_angle([0.3, -0.5, 0.8], 1.1)
w0 = np.array([300.0, -700.0, 500.0])
pos0 = np.array([1e-3, 2e-3, 3e-3])
b = particle_body(p, pos=pos0, quat=q0, vel=(0.1, 0, 0), angvel=w0)
s = b.state
res["mass"] = [s.mass, p.mass]
res["inertia"] = [list(s.inertia), p.inertia.tolist()]
res["aspherical"] = bool(b.aspherical)
res["mask"] = int(b.mask)
res["ori"] = [list(s.ori.__getinitargs__()), q0.tolist()]
r = quat_to_matrix(q0)
L0 = r @ (p.inertia * (r.T @ w0))
res["angmom"] = [list(s.angMom), L0.tolist()]

# ---- free tumbling: angMom conserved, angVel kept (not reset to zero after the first step)
b2 = particle_body(p, pos=pos0 + np.array([0.2e-3, 0, 0]), quat=q0)  # overlaps b: mask=0 must keep them apart
wall_fixed = wall_body((0, 0, 0), (0, 0, 1))
wall_moving = wall_body((0, 0, 5e-3), (0, 0, -1), velocity=(0, 0, -0.5))
ids = O.bodies.append([b, b2, wall_fixed, wall_moving])
O.engines = [
    yade.ForceResetter(),
    yade.InsertionSortCollider([yade.Bo1_LevelSet_Aabb(), yade.Bo1_Wall_Aabb()], verletDist=1e-5),
    yade.NewtonIntegrator(damping=0.0),
]
O.dt = 1e-7
ke0 = 0.5 * p.mass * 0.01 + 0.5 * float((r.T @ w0) @ (p.inertia * (r.T @ w0)))
n = 2000
O.run(n, True)
s = O.bodies[ids[0]].state
res["angmom_after"] = list(s.angMom)
res["angvel_after"] = list(s.angVel)
rr = np.array(s.ori.toRotationMatrix())
wb = rr.T @ np.array(list(s.angVel))
res["ke_ratio"] = (0.5 * p.mass * float(np.dot(list(s.vel), list(s.vel))) + 0.5 * float(wb @ (p.inertia * wb))) / ke0
res["pos_after"] = [list(s.pos), (pos0 + np.array([0.1, 0, 0]) * n * O.dt).tolist()]
res["n_interactions"] = len(O.interactions)
res["has_bounds"] = all(O.bodies[i].bound is not None for i in ids)
res["wall_fixed_pos"] = list(O.bodies[ids[2]].state.pos)
res["wall_moving_pos"] = [list(O.bodies[ids[3]].state.pos), [0.0, 0.0, 5e-3 - 0.5 * n * O.dt]]
try:
    wall_body((0, 0, 0), (0, 1, 1))
    res["tilted_wall_error"] = None
except ValueError as exc:
    res["tilted_wall_error"] = str(exc)

_common.write(res)
