"""Replacing a grain by fragments in the middle of a run (erase + append), by a hand-made split.

A grain is squeezed between a fixed bottom wall and a top wall moving down. At iteration 300 (inside ``O.run``, from the
host's step hook) it is cut in two along a grid plane and replaced; at iteration 600
(inside ``host.run``) the larger piece is cut again. Each fragment is placed from the
parent's pose and gets the rigid-body velocity of the parent at its centroid.

Run: yade -n -x tests/yade_cases/case_replace.py OUT.json
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
import _common  # noqa: E402

import numpy as np  # noqa: E402
from yade import O  # noqa: E402

from idem_yade.particles import grains  # noqa: E402
from idem_yade.mechanics.contact import ContactParams  # noqa: E402
from idem_yade.particles.frames import matrix_to_quat, quat_from_axis_angle, quat_to_matrix  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402
from idem_yade.hosts.yade_host import YadeHost  # noqa: E402

d_vox = 16
h = 0.75e-3 / d_vox
parent = ImageParticle.from_mask(grains.angular_grain(d_vox, angularity=0.5, elongation=1.4, seed=7), h, density=2650.0)

host = YadeHost(ContactParams(), dt=1e-8, damping=0.3, gravity=(0, 0, -9.81))
q0 = quat_from_axis_angle([1.0, 0.4, 0.2], 0.7)
z = (parent.nodes @ quat_to_matrix(q0).T)[:, 2]
wall = host.add_wall((0, 0, 0), (0, 0, 1))
top = host.add_wall((0, 0, z.max() - z.min()), (0, 0, -1), velocity=(0, 0, -1.0))
pid = host.add_particle(parent, pos=(0, 0, -z.min()), quat=q0, vel=(0.01, 0, 0), angvel=(3, -5, 8),
                        meta={"parent": -1, "generation": 0})
host.install()


def world_voxels(particle, pos, quat):
    return pos + particle.voxel_centres("body") @ quat_to_matrix(quat).T


def split(host, id, axis):
    """Cut grain ``id`` by the vertical world plane through its centroid normal to world ``axis``."""
    p = host.particles[id]
    b = O.bodies[id].state
    pos = np.array(b.pos.__getinitargs__())
    quat = np.array(b.ori.__getinitargs__())
    vel = np.array(b.vel.__getinitargs__())
    w = np.array(b.angVel.__getinitargs__())
    r = quat_to_matrix(quat)
    # world coordinate of every voxel of the padded grid
    grid = p.field_origin + p.voxel_size * np.indices(p.mask.shape).reshape(3, -1).T
    side = (pos + p.grid_to_body(grid) @ r.T)[:, axis].reshape(p.mask.shape) < pos[axis]
    pieces = []
    for part in (p.mask & side, p.mask & ~side):
        f = ImageParticle.from_mask(part, p.voxel_size, density=p.density, origin=p.field_origin,
                                    largest_component=True)
        rel = r @ (p.axes.T @ (f.centroid - p.centroid))  # fragment centroid relative to parent's, world
        rf = r @ p.axes.T @ f.axes  # fragment body -> grid -> parent body -> world
        pieces.append(dict(particle=f, pos=pos + rel, quat=matrix_to_quat(rf), vel=vel + np.cross(w, rel), angvel=w,
                           meta={"parent": id, "generation": host.meta[id]["generation"] + 1}))
    # the two halves touch along the cut, where the smoothed fields overlap by a fraction
    # of a voxel: open the cut by that much (and a twentieth of a voxel) along its normal
    u = np.eye(3)[axis]
    fa, fb = pieces[0]["particle"], pieces[1]["particle"]
    ra, rb = quat_to_matrix(pieces[0]["quat"]), quat_to_matrix(pieces[1]["quat"])
    nb_world = pieces[1]["pos"] + fb.nodes @ rb.T
    na_world = pieces[0]["pos"] + fa.nodes @ ra.T
    da, _ = fa.distance((nb_world - pieces[0]["pos"]) @ ra)
    db, _ = fb.distance((na_world - pieces[1]["pos"]) @ rb)
    opening = max(0.0, float(da.max()), float(db.max())) + 0.05 * h
    pieces[0]["pos"] = pieces[0]["pos"] - 0.5 * opening * u
    pieces[1]["pos"] = pieces[1]["pos"] + 0.5 * opening * u
    before = dict(
        mass=p.mass, momentum=(p.mass * vel).tolist(), voxels=world_voxels(p, pos, quat),
    )
    old_ids = host.ids
    new = host.replace(id, pieces)
    after_vox = np.concatenate([world_voxels(pc["particle"], pc["pos"] + sign * 0.5 * opening * u, pc["quat"])
                                for pc, sign in zip(pieces, (1.0, -1.0))])
    a = np.lexsort(before["voxels"].T)
    bb = np.lexsort(after_vox.T)
    states = {i: O.bodies[i].state for i in new}
    return dict(
        iter=O.iter, parent=id, new=new, old_ids=old_ids, ids=host.ids, model_ids=[int(i) for i in host.model.ids],
        particle_ids=sorted(host.particles), meta={str(i): host.meta[i] for i in new},
        parent_is_none=O.bodies[id] is None,
        mass_before=before["mass"], mass_after=sum(pc["particle"].mass for pc in pieces),
        momentum_before=before["momentum"],
        momentum_after=np.sum([s.mass * np.array(s.vel.__getinitargs__()) for s in states.values()], axis=0).tolist(),
        voxels_match=float(np.abs(before["voxels"][a] - after_vox[bb]).max()) if len(a) == len(bb) else None,
        n_voxels=[int(before["voxels"].shape[0]), int(after_vox.shape[0])], opening=opening,
        cached_states_ok=all(s is O.bodies[i].state or s.pos == O.bodies[i].state.pos
                             for i, s in zip(host.ids, host._states)),
    )


events = []


def hook(host, res):
    if O.iter == 300:
        events.append(split(host, pid, axis=0))
    elif O.iter == 600:
        big = max(events[0]["new"], key=lambda i: host.particles[i].mass)
        events.append(split(host, big, axis=1))


host.add_hook(hook, every=100)
O.run(450, True)
mode1 = O.iter
host.run(1549)
# last step: bring the top wall down onto the fragments, so every new body has contact forces
pos, quat, vel, angvel = host.states()
tops = [float((pos[k] + host.particles[i].nodes @ quat_to_matrix(quat[k]).T)[:, 2].max()) for k, i in enumerate(host.ids)]
O.bodies[top].state.pos = (0.0, 0.0, min(tops) - 0.5 * h)
O.bodies[top].state.vel = (0.0, 0.0, 0.0)
host.run(1)
pos, quat, vel, angvel = host.states()
res = host.last
# the one-call state reader against YADE's per-body accessors, bit for bit
per_body = [np.array([s.pos.__getinitargs__() + s.ori.__getinitargs__() + s.vel.__getinitargs__()
                      + s.angVel.__getinitargs__() for s in (O.bodies[i].state for i in host.ids)])]
host._read_states()
bulk_states = [np.hstack(host.states()), np.hstack(host._views)]
# a wall's control set mid-run keeps the work the walls did since the last replacement
work_before = host.wall_work()
host.set_wall_velocity(top, (0.0, 0.0, -1.0))
work_after = host.wall_work()
_common.write(dict(
    work_before=[work_before[wall], work_before[top]], work_after=[work_after[wall], work_after[top]],
    events=events, iter_after_orun=mode1, iter=O.iter, ids=host.ids,
    finite=bool(np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and np.all(np.isfinite(angvel))),
    voxel_size=h, result_ids=[int(i) for i in res.ids],
    wall_force=[host.wall_force(wall).tolist(), host.wall_force(top).tolist()],
    model_wall_force=res.wall_force.tolist(), result_wall_ids=[int(i) for i in res.wall_ids],
    forces=[list(O.forces.f(i)) for i in host.ids], model_force=res.force.tolist(),
    torques=[list(O.forces.t(i)) for i in host.ids], model_torque=res.torque.tolist(),
    per_body_states=per_body[0].tolist(), bulk_states=[a.tolist() for a in bulk_states],
))
