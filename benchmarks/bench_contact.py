"""Speed of the contact step: three angular grains of 0.75 mm stacked between two walls.

Run with Debian's interpreter from the repository root::

    /usr/bin/python3 benchmarks/bench_contact.py [--steps N] [--repeat R]

Prints a table: µs per contact step (ContactModel.compute, with and without details;
the numba kernel alone), node queries per second of the whole step, and the standalone
engine's full step (contact + integration + walls). Target (issue 3): <= 100 µs per
contact step, so the paper's 200,000-step compression costs about 20 s of contact work;
(issue 11) the adaptive time step costs under 5 % of a step.
Numbers are noisy on a shared machine: the table shows the best of ``--repeat`` runs.

The contact rows step a *static* stack, so temporal culling (``ContactModel.
temporal_culling``: nodes that cannot have reached the other body are not queried) skips
every node found outside once; ``--no-culling`` measures the full query load, which is
the cost of a step in which everything moves. The standalone row moves the stack.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from idem_yade.particles import grains  # noqa: E402
from idem_yade.mechanics._contact_kernel import _contact_kernel  # noqa: E402
from idem_yade.mechanics.contact import ContactModel, ContactParams  # noqa: E402
from idem_yade.particles.frames import random_quat  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402
from idem_yade.mechanics.scene import Scene  # noqa: E402
from idem_yade.mechanics.integrator import Engine  # noqa: E402

VOXEL = 12.5e-6  # m: 60 voxels across a 0.75 mm grain
DIAMETER_VOX = 60
OVERLAP = 0.5e-6  # m, initial overlap of each contact (0.04 voxel)


def build_stack(seed=0):
    """Three angular grains stacked along z between a bottom and a top wall, each contact ``OVERLAP`` deep."""
    rng = np.random.default_rng(seed)
    parts = [
        ImageParticle.from_mask(grains.angular_grain(DIAMETER_VOX, angularity=0.6, elongation=1.2, seed=seed + k),
                                VOXEL, density=2650.0)
        for k in range(3)
    ]
    quats = random_quat(rng, 3)
    model = ContactModel(ContactParams())
    for k, p in enumerate(parts):
        model.add_body(k, p)
    pos = np.zeros((3, 3))
    # bottom grain: lowest node OVERLAP below z = 0
    from idem_yade.particles.frames import quat_to_matrix

    rot = quat_to_matrix(quats)
    z_low = [(p.nodes @ r.T)[:, 2].min() for p, r in zip(parts, rot)]
    z_high = [(p.nodes @ r.T)[:, 2].max() for p, r in zip(parts, rot)]
    pos[0, 2] = -z_low[0] - OVERLAP
    # each next grain: lowered by bisection until its deepest overlap with the one below is OVERLAP
    for k in (1, 2):
        lo = pos[k - 1, 2] + z_high[k - 1] - z_low[k] - 2 * parts[k].bounding_radius  # deep overlap
        hi = pos[k - 1, 2] + z_high[k - 1] - z_low[k] + VOXEL  # apart
        pair = ContactModel(ContactParams())
        pair.add_body(0, parts[k - 1])
        pair.add_body(1, parts[k])
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            pp = np.array([pos[k - 1], [pos[k - 1, 0], pos[k - 1, 1], mid]])
            ov = pair.overlaps(pair.ids, pp, quats[[k - 1, k]])
            depth = ov[0].depth if ov else 0.0
            if depth > OVERLAP:
                lo = mid
            else:
                hi = mid
        pos[k, 2] = lo
    top = pos[2, 2] + z_high[2] - OVERLAP
    return parts, pos, quats, top


def best_time(fn, n, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000, help="steps per timing run")
    ap.add_argument("--repeat", type=int, default=5, help="timing runs (best is shown)")
    ap.add_argument("--no-culling", action="store_true", help="query every node every step (no temporal culling)")
    args = ap.parse_args(argv)

    parts, pos, quats, top = build_stack()
    model = ContactModel(ContactParams(), temporal_culling=not args.no_culling)
    for k, p in enumerate(parts):
        model.add_body(k, p)
    model.add_wall(10, (0.0, 0.0, 1.0))
    model.add_wall(11, (0.0, 0.0, -1.0))
    ids = model.ids
    wall_pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, top]])
    wall_vel = np.zeros((2, 3))
    vel = np.zeros((3, 3))
    angvel = np.zeros((3, 3))
    dt = 1e-9
    res = model.compute(ids, pos, quats, vel, angvel, wall_pos, wall_vel, dt, want_details=True)
    n_nodes = [p.n_nodes for p in parts]

    def step():
        model.compute(ids, pos, quats, vel, angvel, wall_pos, wall_vel, dt)

    def step_details():
        model.compute(ids, pos, quats, vel, angvel, wall_pos, wall_vel, dt, want_details=True)

    m = model
    kernel_args = (m._bint, m._bflt, m._axes, m._nodes, m._cl, m._cl_node, m._pool, m._wall_normal,
                   m._pairs, m._histbuf, m._stamp, pos, quats, vel, angvel, wall_pos, wall_vel, m._ref_pos,
                   m._ref_quat, m._ref_wall, m._fpar, m._ipar, m._rot, m._force, m._torque, m._wall_force,
                   m._bout, m._rec_int, m._rec_flt, m._info, m._travel, m._recheck, m._pout)

    def kernel():
        _contact_kernel(*kernel_args)

    t_step = best_time(step, args.steps, args.repeat)
    t_det = best_time(step_details, max(args.steps // 5, 1), args.repeat)
    t_kernel = best_time(kernel, args.steps, args.repeat)
    queries = int(model.compute(ids, pos, quats, vel, angvel, wall_pos, wall_vel, dt).n_queries)

    # the standalone engine on the same loaded stack: every timed step starts from the
    # benchmark state (reset in place, its cost measured and taken off), so that it is
    # the loaded contact step + integration + walls, not grains flying apart
    scene = Scene(dt=dt, damping=0.2)
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    scene.add_wall((0.0, 0.0, top), (0.0, 0.0, -1.0), velocity=(0.0, 0.0, -2.0))  # the paper's 2 m/s
    for k, p in enumerate(parts):
        scene.add_body(p, pos=pos[k], quat=quats[k])
    engine = Engine(scene, allow_overlap=True, overlap_tolerance=2 * OVERLAP)
    saved = [a.copy() for a in (engine.pos, engine.quat, engine.vel, engine.angvel, engine.angmom, engine.wall_pos)]
    live = (engine.pos, engine.quat, engine.vel, engine.angvel, engine.angmom, engine.wall_pos)

    def reset():
        for a, b in zip(live, saved):
            a[...] = b

    def engine_step():
        reset()
        engine.step()

    t_engine = best_time(engine_step, args.steps, args.repeat) - best_time(reset, args.steps, args.repeat)
    last = engine.last_contacts

    # the adaptive time step: its Python rule per step (TimeStep.next), and the engine's
    # step with the adaptive rule against the fixed one, alternately in this process
    ts = engine.timestep
    dtc = float(model.dt_critical)
    t_rule = best_time(lambda: ts.next(dtc), args.steps, args.repeat)
    ratios = []
    for _ in range(args.repeat):
        times = {}
        for mode in ("adaptive", "fixed"):
            scene.dt_mode = mode
            engine.sync_from_scene()
            times[mode] = best_time(engine_step, args.steps // 2, 1)
        ratios.append(times["adaptive"] / times["fixed"])
    scene.dt_mode = "adaptive"
    engine.sync_from_scene()

    print(f"three angular grains, d = 0.75 mm, {DIAMETER_VOX} voxels across (h = {VOXEL * 1e6:.1f} µm), "
          f"nodes {n_nodes} (total {sum(n_nodes)}), two walls")
    print(f"contacts: {res.n_contact_nodes} penetrating nodes, max overlap {res.max_overlap * 1e6:.2f} µm, "
          f"{res.n_pairs} candidate pairs; dt_crit (all nodes) = {model.critical_timestep():.3g} s, "
          f"of the contacts = {res.dt_critical:.3g} s")
    print()
    print(f"{'quantity':<52}{'value':>14}")
    print("-" * 66)
    print(f"{'contact step, ContactModel.compute (µs)':<52}{t_step * 1e6:>14.1f}")
    print(f"{'contact step with details (µs)':<52}{t_det * 1e6:>14.1f}")
    print(f"{'numba kernel alone (µs)':<52}{t_kernel * 1e6:>14.1f}")
    print(f"{'Python overhead per step (µs)':<52}{(t_step - t_kernel) * 1e6:>14.1f}")
    print(f"{'node queries per step (field + plane + cluster)':<52}{queries:>14d}")
    print(f"{'node queries per second of the whole step':<52}{queries / t_step:>14.3g}")
    print(f"{'standalone engine full step (µs)':<52}{t_engine * 1e6:>14.1f}")
    print(f"{'  adaptive time-step rule per step (µs)':<52}{t_rule * 1e6:>14.2f}")
    print(f"{'  its share of the engine step (%)':<52}{100 * t_rule / t_engine:>14.1f}")
    print(f"{'  engine step adaptive / fixed (median of runs)':<52}{float(np.median(ratios)):>14.3f}")
    print(f"{'  critical step of the contacts (s)':<52}{dtc:>14.3g}")
    print(f"{'  its last step: penetrating nodes':<52}{last.n_contact_nodes:>14d}")
    print(f"{'  its last step: top wall force (N)':<52}{engine.wall_force[1, 2]:>14.3g}")
    print(f"{'200,000 standalone steps (s)':<52}{2e5 * t_engine:>14.1f}")
    print(f"{'200,000 steps of contact (s)':<52}{2e5 * t_step:>14.1f}")
    print(f"{'target per contact step (µs)':<52}{100.0:>14.1f}")
    print()
    collision_table()


def _support_node(particle):
    """The most central node that is the farthest node along its own field normal."""
    _, g = particle.distance(particle.nodes)
    normals = -g / np.linalg.norm(g, axis=1, keepdims=True)
    best = None
    for k in range(particle.n_nodes):
        if np.max((particle.nodes - particle.nodes[k]) @ normals[k]) <= 1e-15:
            off = np.arccos(min(1.0, normals[k] @ particle.nodes[k] / np.linalg.norm(particle.nodes[k])))
            if best is None or off < best[0]:
                best = (off, k)
    return particle.nodes[best[1]], normals[best[1]]


def _turn(a, b):
    v = np.cross(a, b)
    c = float(a @ b)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def collision_table():
    """Contact duration of a head-on impact of two 0.75 mm spheres (60 voxels), Table-1 springs."""
    from idem_yade.particles.frames import matrix_to_quat, quat_to_matrix
    from idem_yade.mechanics.scene import Material

    sphere = ImageParticle.from_mask(grains.sphere(DIAMETER_VOX), VOXEL, density=2650.0)
    node, normal = _support_node(sphere)
    up = matrix_to_quat(_turn(normal, np.array([0.0, 0.0, 1.0])))
    down = matrix_to_quat(_turn(normal, np.array([0.0, 0.0, -1.0])))
    dt = 1e-9
    print(f"head-on impact, two spheres d = 0.75 mm ({DIAMETER_VOX} voxels, {sphere.n_nodes} nodes), kn = ks = 7e6 N/m, "
          f"mu = 0, no damping, dt = {dt:.0e} s")
    print(f"{'speed (m/s)':>12}{'duration (µs)':>15}{'max overlap (µm)':>18}{'max nodes':>11}{'KE after/before':>17}")
    for v in (0.1, 0.3, 1.0, 3.0, 10.0, 30.0):
        scene = Scene(material=Material(mu=0.0), dt=dt, damping=0.0)
        gap = 1e-8
        scene.add_body(sphere, pos=np.array([0.0, 0.0, -gap]) - quat_to_matrix(up) @ node, vel=(0.0, 0.0, v / 2), quat=up)
        scene.add_body(sphere, pos=np.array([0.0, 0.0, gap]) - quat_to_matrix(down) @ node, vel=(0.0, 0.0, -v / 2),
                       quat=down)
        engine = Engine(scene)
        ke0 = scene.kinetic_energy()
        steps = 0
        max_ov = 0.0
        max_nodes = 0
        while True:
            engine.step()
            c = engine.last_contacts
            if c.n_contact_nodes:
                steps += 1
                max_ov = max(max_ov, c.max_overlap)
                max_nodes = max(max_nodes, c.n_contact_nodes)
            elif steps:
                break
        engine.sync()
        print(f"{v:>12.1f}{steps * dt * 1e6:>15.3f}{max_ov * 1e6:>18.3f}{max_nodes:>11d}"
              f"{scene.kinetic_energy() / ke0:>17.5f}")


if __name__ == "__main__":
    main()
