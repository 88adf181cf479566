"""LS-DEM style check: our image-based sphere next to YADE's analytic Sphere–Wall contact.

Our sphere (node contacts through the host, mask 0) and a YADE ``Sphere`` of the same
volume-equivalent radius (``Ig2_Wall_Sphere_ScGeom``) sit at the same place, each
against its own wall on the same plane; for each of the six wall orientations, several
penetration depths and two grain orientations, one step is run and the penetration
depth and contact normal of both are recorded.

Run: yade -n -x tests/yade_cases/case_lsdem.py OUT.json [d_vox]
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402

import numpy as np  # noqa: E402
import yade  # noqa: E402
from yade import O, Vector3  # noqa: E402

from idem_yade.particles import grains  # noqa: E402
from idem_yade.mechanics.contact import ContactParams  # noqa: E402
from idem_yade.particles.frames import random_quat  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402
from idem_yade.hosts.yade_host import YadeHost  # noqa: E402

d_vox = int(sys.argv[2]) if len(sys.argv) > 2 else 24
h = 0.75e-3 / d_vox
p = ImageParticle.from_mask(grains.sphere(d_vox), h, density=2650.0)
radius = 0.5 * p.equivalent_diameter
L = 4.0 * radius

host = YadeHost(ContactParams(), dt=1e-9, damping=0.0)
planes = []  # (axis, sense, coordinate)
for axis in range(3):
    for sense, coord in ((1, 0.0), (-1, L)):
        n = np.zeros(3)
        n[axis] = sense
        point = np.zeros(3)
        point[axis] = coord
        planes.append((axis, sense, coord, host.add_wall(point, n)))
g = host.add_particle(p, pos=(L / 2, L / 2, L / 2))
mat = O.materials.append(yade.FrictMat(young=1e9, poisson=0.3, frictionAngle=0.0, density=2650.0))
ywalls = [O.bodies.append(yade.utils.wall(coord, axis=axis, sense=sense, material=mat)) for axis, sense, coord, _ in planes]
ysph = O.bodies.append(yade.utils.sphere((L / 2, L / 2, L / 2), radius, material=mat))

host.add_hook(lambda host, res: None, every=1)  # a hook every step: every result keeps its node details
host.install(collider=False)
# YADE's own analytic contact runs in the same step, before our engine and NewtonIntegrator
O.engines = O.engines[:1] + [
    yade.InsertionSortCollider([yade.Bo1_Sphere_Aabb(), yade.Bo1_Wall_Aabb()], verletDist=0),
    yade.InteractionLoop([yade.Ig2_Wall_Sphere_ScGeom()], [yade.Ip2_FrictMat_FrictMat_FrictPhys()],
                         [yade.Law2_ScGeom_FrictPhys_CundallStrack()]),
] + O.engines[1:]

rng = np.random.default_rng(5)
orientations = [np.array([1.0, 0.0, 0.0, 0.0]), random_quat(rng)]
depths = [0.25 * h, 0.5 * h, 1.0 * h, 2.0 * h]
rows = []
for (axis, sense, coord, wid), ywid in zip(planes, ywalls):
    for k, q in enumerate(orientations):
        for depth in depths:
            c = np.full(3, L / 2)
            c[axis] = coord + sense * (radius - depth)
            for bid in (g, ysph):
                s = O.bodies[bid].state
                s.pos = Vector3(*c.tolist())
                s.vel = s.angVel = s.angMom = Vector3(0, 0, 0)
            O.bodies[g].state.ori = yade.Quaternion(*q.tolist())
            host.model.reset_history()
            O.step()
            res = host.last
            pt = res.patches(g)
            mine = [i for i in range(pt.n) if pt.other[i] == wid]
            yi = O.interactions[ywid, ysph] if O.interactions.has(ywid, ysph) else None
            rows.append(dict(
                axis=axis, sense=sense, orientation=k, depth=depth,
                yade_depth=(yi.geom.penetrationDepth if yi is not None and yi.isReal else None),
                yade_normal=(list(yi.geom.normal) if yi is not None and yi.isReal else None),
                our_depth=(float(pt.max_overlap[mine[0]]) if mine else None),
                our_normal=(pt.normal[mine[0]].tolist() if mine else None),
                our_nodes=(int(pt.n_nodes[mine[0]]) if mine else 0),
                yade_point=(list(yi.geom.contactPoint) if yi is not None and yi.isReal else None),
                our_point=(pt.point[mine[0]].tolist() if mine else None),
                our_force=(pt.force[mine[0]].tolist() if mine else None),
                our_torque=res.torque[list(res.ids).index(g)].tolist(),
                centre=c.tolist(),
                other_contacts=int(pt.n - len(mine)),
            ))

node_r = np.linalg.norm(p.nodes, axis=1)
_common.write(dict(voxel_size=h, radius=radius, node_radius_mean=float(node_r.mean()),
                   node_radius_min=float(node_r.min()), node_radius_max=float(node_r.max()), rows=rows))
