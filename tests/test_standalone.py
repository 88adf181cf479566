"""The standalone engine: YADE's integrator and damping, resting, collisions, rigid-body rotation, friction, errors."""

import math
import re

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial import ConvexHull

from idem_yade.particles import grains
from idem_yade.mechanics.contact import ContactModel, ContactParams
from idem_yade.particles.frames import matrix_to_quat, quat_multiply, quat_to_matrix, random_quat
from idem_yade.particles.particle import ImageParticle
from idem_yade.mechanics.scene import Material, Scene
from idem_yade.mechanics.integrator import Engine, integrate, integrate_numpy

H = 1e-3 / 24  # m: a 1 mm sphere is 24 voxels across
G = 9.81


@pytest.fixture(scope="module")
def sphere():
    return ImageParticle.from_mask(grains.sphere(24), H, density=2650.0)


def _rotation_to(a, b):
    """Proper rotation matrix turning unit vector a onto unit vector b."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1.0 + 1e-12:
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _resting_facets(particle):
    """Hull facets of the nodes on which the grain can rest (centroid above the facet).

    Yields ``(outward normal, smallest distance from the centroid's foot to an edge, inward
    normal of that edge)`` in the body frame.
    """
    hull = ConvexHull(particle.nodes)
    for simplex, eq in zip(hull.simplices, hull.equations):
        n = eq[:3]
        foot = -eq[3] * n  # foot of the centroid (body origin) on the facet plane
        tri = particle.nodes[simplex]
        edges = []
        for k in range(3):
            a, b, c = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            m = np.cross(n, b - a)
            m /= np.linalg.norm(m)
            if (c - a) @ m < 0.0:
                m = -m
            edges.append(((foot - a) @ m, m))
        d, m = min(edges, key=lambda e: e[0])
        if d > 0.0:
            yield n, d, m


def _resting_state(particle, *, most_stable):
    """Orientation that puts a hull facet flat on a floor (z = 0); with ``most_stable`` the
    facet whose edges are farthest from the centroid's foot, else the one with an edge
    nearest to it (and the horizontal direction across that edge)."""
    facets = list(_resting_facets(particle))
    n, d, m = max(facets, key=lambda f: f[1]) if most_stable else min(facets, key=lambda f: f[1])
    rot = _rotation_to(n, np.array([0.0, 0.0, -1.0]))
    quat = matrix_to_quat(rot)
    z_low = float((particle.nodes @ quat_to_matrix(quat).T)[:, 2].min())
    return quat, z_low, quat_to_matrix(quat) @ (-m), d


# ---------------------------------------------------------------------------------------
# the integrator
# ---------------------------------------------------------------------------------------


def _random_state(rng, nb):
    return dict(
        pos=rng.normal(size=(nb, 3)),
        quat=random_quat(rng, nb),
        vel=rng.normal(size=(nb, 3)),
        angvel=rng.normal(size=(nb, 3)) * 10.0,
        angmom=rng.normal(size=(nb, 3)),
        inv_mass=rng.uniform(0.5, 2.0, nb),
        inertia=rng.uniform(0.5, 2.0, (nb, 3)),
        fixed=np.array([False, True, False, False, True, False]),
        force=rng.normal(size=(nb, 3)),
        torque=rng.normal(size=(nb, 3)),
    )


def test_integrator_matches_numpy_reference():
    rng = np.random.default_rng(0)
    a = _random_state(rng, 6)
    b = {k: v.copy() for k, v in a.items()}
    for _ in range(20):
        integrate(**{k: a[k] for k in a}, gravity=(0.0, 0.0, -9.81), damping=0.3, dt=1e-3)
        integrate_numpy(**{k: b[k] for k in b}, gravity=(0.0, 0.0, -9.81), damping=0.3, dt=1e-3)
    for key in ("pos", "quat", "vel", "angvel", "angmom"):
        np.testing.assert_allclose(a[key], b[key], rtol=1e-12, atol=1e-12, err_msg=key)
    np.testing.assert_allclose(np.linalg.norm(a["quat"], axis=1), 1.0, rtol=1e-14)


def test_one_step_is_yades_step():
    """Leapfrog with YADE's local damping (NewtonIntegrator 2023.02a, dampGravity=True)."""
    lam, dt, m = 0.4, 1e-3, 2.0
    g = np.array([0.0, 0.0, -9.81])
    f = np.array([3.0, -1.0, 0.5])
    v0 = np.array([1.0, 0.02, -0.01])
    st = dict(pos=np.zeros((1, 3)), quat=np.array([[1.0, 0.0, 0.0, 0.0]]), vel=v0[None].copy(),
              angvel=np.array([[0.0, 2.0, -3.0]]), angmom=np.array([[0.0, 2.0, -3.0]]), inv_mass=np.array([1.0 / m]),
              inertia=np.ones((1, 3)), fixed=np.zeros(1, dtype=bool), force=f[None], torque=np.array([[5.0, 1.0, 1.0]]))
    integrate(**st, gravity=g, damping=lam, dt=dt)
    a = f / m + g
    a = a * (1.0 - lam * np.sign(a * (v0 + 0.5 * dt * a)))  # cundallDamp2nd
    v1 = v0 + dt * a
    np.testing.assert_allclose(st["vel"][0], v1, rtol=1e-15)
    np.testing.assert_allclose(st["pos"][0], dt * v1, rtol=1e-15)
    # cundallDamp1st on the torque with the angular velocity: (5, 1, 1)·(0, 2, -3) -> (5, 0.6, 1.4)
    np.testing.assert_allclose(st["angmom"][0], [0.0, 2.0, -3.0] + dt * np.array([5.0, 0.6, 1.4]), rtol=1e-15)


def test_symmetric_top_turns_uniformly():
    """A body spinning about a principal axis turns at constant rate about it: angle = ω t."""
    w, dt, n = 3.0, 1e-3, 500
    st = dict(pos=np.zeros((1, 3)), quat=np.array([[1.0, 0.0, 0.0, 0.0]]), vel=np.zeros((1, 3)),
              angvel=np.array([[0.0, 0.0, w]]), angmom=np.array([[0.0, 0.0, 3.0 * w]]), inv_mass=np.ones(1),
              inertia=np.array([[1.0, 2.0, 3.0]]), fixed=np.zeros(1, dtype=bool), force=np.zeros((1, 3)),
              torque=np.zeros((1, 3)))
    for _ in range(n):
        integrate(**st, gravity=np.zeros(3), damping=0.0, dt=dt)
    angle = 2.0 * math.atan2(st["quat"][0, 3], st["quat"][0, 0])
    assert angle == pytest.approx(w * n * dt, rel=1e-6)
    np.testing.assert_allclose(st["angvel"][0], [0.0, 0.0, w], atol=1e-12)


# ---------------------------------------------------------------------------------------
# physics in the engine
# ---------------------------------------------------------------------------------------


def test_sphere_rests_on_wall_under_gravity(sphere):
    """Damped sphere on its most stable node facet: wall force = weight within 0.5 %; the springs are the nodes behind the wall."""
    quat, z_low, _, _ = _resting_state(sphere, most_stable=True)
    weight = sphere.mass * G
    kn = 7e6
    scene = Scene(gravity=(0.0, 0.0, -G), dt=6e-9, damping=0.3)
    floor = scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    body = scene.add_body(sphere, pos=(0.0, 0.0, -z_low), quat=quat)
    engine = Engine(scene)
    engine.run(6000, progress=False)
    assert abs(-engine.wall_force[0, 2] - weight) < 0.005 * weight
    np.testing.assert_allclose(engine.wall_force[0, :2], 0.0, atol=1e-3 * weight)
    assert np.linalg.norm(scene.bodies[body.id].vel) < 1e-6
    # the springs of the next step are exactly the nodes behind the plane, each kn * w_p * depth
    depth = -scene.bodies[body.id].nodes_world()[:, 2]
    w = engine.model.node_weights(body.id)[depth > 0.0]
    behind = depth[depth > 0.0]
    engine.step(want_details=True)
    res = engine.last_contacts
    nodes = res.node_forces(body.id)
    assert res.n_contact_nodes == nodes.n == behind.size >= 3
    # (to the round-off of a world position, ~1e-19 m)
    np.testing.assert_allclose(np.sort(nodes.overlap), np.sort(behind), rtol=0, atol=1e-18)
    assert res.max_overlap == pytest.approx(behind.max(), abs=1e-18)
    assert nodes.force[:, 2].sum() == pytest.approx(kn * (w * behind).sum(), rel=1e-5)
    assert np.all(nodes.other == floor.id) and np.all(nodes.is_wall)


def _aligned_pair(particle):
    """Head-on geometry: each sphere's support node (the farthest node along its own field
    normal, the most central such node) on the z axis with that normal along ±z.

    Returns ``(quat_up, quat_down, node, off_centre)``: orientations turning the normal to +z
    and to −z, the node, and the angle between its normal and its radius (rad).
    """
    _, g = particle.distance(particle.nodes)
    normals = -g / np.linalg.norm(g, axis=1, keepdims=True)
    best = None
    for k in range(particle.n_nodes):
        if np.max((particle.nodes - particle.nodes[k]) @ normals[k]) <= 1e-15:
            off_centre = np.arccos(min(1.0, normals[k] @ particle.nodes[k] / np.linalg.norm(particle.nodes[k])))
            if best is None or off_centre < best[0]:
                best = (off_centre, k)
    k = best[1]
    up = matrix_to_quat(_rotation_to(normals[k], np.array([0.0, 0.0, 1.0])))
    down = matrix_to_quat(_rotation_to(normals[k], np.array([0.0, 0.0, -1.0])))
    return up, down, particle.nodes[k], best[0]


def _collide(particle, v, material, dt):
    """Two equal spheres meeting head-on at relative speed v; returns (engine, scene, steps in contact, before)."""
    up, down, node, _ = _aligned_pair(particle)
    scene = Scene(material=material, dt=dt, damping=0.0)
    gap = 1e-8
    scene.add_body(particle, pos=np.array([0.0, 0.0, -gap]) - quat_to_matrix(up) @ node, vel=(0.0, 0.0, v / 2), quat=up)
    scene.add_body(particle, pos=np.array([0.0, 0.0, gap]) - quat_to_matrix(down) @ node, vel=(0.0, 0.0, -v / 2),
                   quat=down)
    engine = Engine(scene)
    before = dict(p=scene.momentum(), ke=scene.kinetic_energy(), v=[b.vel.copy() for b in scene.bodies.values()])
    in_contact = 0
    for _ in range(200000):
        engine.step()
        if engine.last_contacts.n_contact_nodes:
            in_contact += 1
        elif in_contact:
            break
    engine.sync()
    return engine, scene, in_contact, before


def test_head_on_collision_conserves_momentum_and_exchanges_velocities(sphere):
    """Table-1 springs, no damping, no friction, 1 m/s: momentum to 1e-10, energy to 2 %, velocities swapped."""
    v = 1.0
    _, scene, steps, before = _collide(sphere, v, Material(mu=0.0), 4e-9)
    assert steps > 50  # the contact is resolved in many steps
    p = scene.momentum()
    assert np.linalg.norm(p - before["p"]) <= 1e-10 * sphere.mass * v
    assert scene.kinetic_energy() == pytest.approx(before["ke"], rel=0.02)
    after = [b.vel for b in scene.bodies.values()]
    # equal masses swap velocities: along the axis to 0.5 %; across it, the pixelated sphere's support
    # node has its normal a little off the radius (0.8° on one CPU's build of the image), and the
    # surfaces meet a little off the line of centres: a sideways velocity of order v × that angle
    _, _, _, off_centre = _aligned_pair(sphere)
    for a, b in ((after[0], before["v"][1]), (after[1], before["v"][0])):
        assert a[2] == pytest.approx(b[2], abs=0.005 * v)
        assert np.hypot(a[0], a[1]) <= 0.005 * v + 1.5 * v * math.sin(off_centre)


def test_contact_duration_falls_as_impact_speed_rises():
    """Node springs on a curved surface stiffen with overlap: faster impacts are shorter.

    The stiffening shows once the overlap engages several nodes (δ R / s² ≳ 1, node
    spacing s), so this test uses softer springs (7e3 N/m) and a node per voxel on a
    1 mm sphere of 24 voxels; with Table-1 springs (7e6 N/m, 2-voxel spacing) the same
    collision touches 1–2 nodes up to ~3 m/s and lasts ≈ 0.75 µs at every speed.
    Measured when written: 0.3 m/s → 23.6 µs, 1 m/s → 13.4 µs, 3 m/s → 9.2 µs
    (benchmarks/bench_contact.py prints the table for the 0.75 mm, 60-voxel grain).
    """
    particle = ImageParticle.from_mask(grains.sphere(24), H, density=2650.0, node_spacing=H)
    material = Material(kn=7e3, ks=7e3, mu=0.0)
    durations = []
    for v in (0.3, 1.0, 3.0):
        _, scene, steps, before = _collide(particle, v, material, 1e-7)
        assert scene.kinetic_energy() == pytest.approx(before["ke"], rel=0.02)
        assert np.linalg.norm(scene.momentum() - before["p"]) <= 1e-10 * particle.mass * v
        durations.append(steps * 1e-7)
    assert durations[0] > 1.2 * durations[1] > 1.2 * 1.2 * durations[2]


@pytest.fixture(scope="module")
def ellipsoid():
    return ImageParticle.from_mask(grains.ellipsoid((14, 10, 6)), 1e-3 / 28, density=2650.0)


def _spin(particle, axis, omega, eps, dt, n, every):
    wb = np.full(3, eps * omega)
    wb[axis] = omega
    scene = Scene(dt=dt, damping=0.0)
    q0 = random_quat(np.random.default_rng(1))
    scene.add_body(particle, quat=q0, angvel=quat_to_matrix(q0) @ wb)
    engine = Engine(scene)
    inertia = particle.inertia
    out = dict(t=[], wb=[], L=[], E=[])
    for k in range(n // every):
        engine.step(every)
        r = quat_to_matrix(engine.quat[0])
        w = r.T @ engine.angvel[0]
        lb = r.T @ engine.angmom[0]
        out["t"].append((k + 1) * every * dt)
        out["wb"].append(w)
        out["L"].append(r @ (inertia * w))  # what an observer computes from orientation and ω
        out["E"].append(0.5 * np.sum(lb**2 / inertia))
    out = {k: np.array(v) for k, v in out.items()}
    return out, wb, inertia


def test_tennis_racket_flip_keeps_angular_momentum(ellipsoid):
    """Free spin about the intermediate axis flips over (as scipy's Euler equations say) and |L| stays."""
    dt = 2e-9
    omega = 1e-3 / dt
    out, wb, inertia = _spin(ellipsoid, 1, omega, 1e-3, dt, 80000, 40)
    l0 = quat_to_matrix(random_quat(np.random.default_rng(1))) @ (inertia * wb)
    assert np.max(np.abs(np.linalg.norm(out["L"], axis=1) / np.linalg.norm(l0) - 1.0)) < 0.005
    e0 = 0.5 * np.sum(inertia * wb**2)
    assert np.max(np.abs(out["E"] / e0 - 1.0)) < 0.005
    # flips: the intermediate component changes sign, more than once over the run
    w1 = out["wb"][:, 1]
    flips = out["t"][np.flatnonzero(np.diff(np.sign(w1)) != 0)]
    assert flips.size >= 2 and w1.min() < -0.99 * omega

    def euler(t, w):
        i0, i1, i2 = inertia
        return [(i1 - i2) * w[1] * w[2] / i0, (i2 - i0) * w[2] * w[0] / i1, (i0 - i1) * w[0] * w[1] / i2]

    sol = solve_ivp(euler, (0.0, 1.2 * flips[0]), wb, rtol=1e-11, atol=1e-12 * omega, dense_output=True)
    t_fine = np.linspace(0.5 * flips[0], 1.2 * flips[0], 20001)
    w1_ref = sol.sol(t_fine)[1]
    flip_ref = t_fine[np.flatnonzero(np.diff(np.sign(w1_ref)) != 0)[0]]
    assert flips[0] == pytest.approx(flip_ref, rel=0.02)


def test_spin_about_major_axis_is_stable(ellipsoid):
    dt = 2e-9
    omega = 1e-3 / dt
    out, wb, inertia = _spin(ellipsoid, 2, omega, 1e-3, dt, 20000, 100)
    assert np.all(np.abs(out["wb"][:, 2]) > 0.999 * omega)
    assert np.all(np.abs(out["wb"][:, :2]) < 0.01 * omega)
    assert np.max(np.abs(np.linalg.norm(out["L"], axis=1) / np.linalg.norm(inertia * wb) - 1.0)) < 1e-9


def test_sliding_sphere_decelerates_with_mu_g(sphere):
    """Friction decelerates a sliding sphere at μ g (within 5 %) until it rolls at 5/7 of its speed.

    The sphere sits on a node facet with an edge almost under its centroid and slides
    across that edge, so that it tips about it as little as possible (a node sphere
    pivoting about a node at distance e ahead of the centroid loads the wall by an extra
    ~ 2.5 μ e / R of its weight).
    """
    quat, z_low, direction, e = _resting_state(sphere, most_stable=False)
    assert e < 0.01 * sphere.bounding_radius
    mu = 0.4
    scene = Scene(material=Material(mu=mu), gravity=(0.0, 0.0, -G), dt=6e-9, damping=0.3)
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    scene.add_body(sphere, pos=(0.0, 0.0, -z_low), quat=quat)
    engine = Engine(scene)
    engine.run(5000, progress=False)
    scene.damping = 0.0
    v0 = 2e-3
    engine.vel[0] = v0 * direction
    t_roll = 2.0 * v0 / (7.0 * mu * G)
    n_out = 100
    every = int(1.5 * t_roll / scene.dt / n_out)
    t, v = [], []
    for k in range(n_out):
        engine.step(every)
        t.append((k + 1) * every * scene.dt)
        v.append(engine.vel[0] @ direction)
    t, v = np.array(t), np.array(v)
    sliding = t < 0.8 * t_roll
    decel = -np.polyfit(t[sliding], v[sliding], 1)[0]
    assert decel == pytest.approx(mu * G, rel=0.05)
    rolling = t > 1.1 * t_roll
    np.testing.assert_allclose(v[rolling], 5.0 / 7.0 * v0, rtol=0.02)


@pytest.fixture(scope="module")
def block():
    return ImageParticle.from_mask(np.ones((20, 20, 20), dtype=bool), 1e-3 / 20, density=2650.0)


def _pressed_block(block, pull, damping):
    """A cube pressed on a wall by 1 N (its weight is ~1e-12 m of node overlap, below the
    ~1e-11 m scatter of its face nodes), then pulled sideways by ``pull`` N."""
    q = matrix_to_quat(block.axes)  # faces on the world axes
    z_low = float((block.nodes @ quat_to_matrix(q).T)[:, 2].min())
    scene = Scene(dt=2e-9, damping=0.3)
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    b = scene.add_body(block, pos=(0.0, 0.0, -z_low), quat=q, force=(0.0, 0.0, -1.0))
    engine = Engine(scene)
    engine.run(4000, progress=False)
    assert -engine.wall_force[0, 2] == pytest.approx(1.0, rel=1e-3)
    scene.bodies[b.id].force = np.array([pull, 0.0, -1.0])
    scene.damping = damping
    engine.sync_from_scene()
    x0 = engine.pos[0, 0]
    t, x, v = [], [], []
    for k in range(100):
        engine.step(100)
        t.append((k + 1) * 100 * scene.dt)
        x.append(engine.pos[0, 0] - x0)
        v.append(engine.vel[0, 0])
    return np.array(t), np.array(x), np.array(v)


def test_block_pulled_below_mu_n_does_not_slide(block):
    mu, normal = 0.4, 1.0
    _, x, _ = _pressed_block(block, 0.5 * mu * normal, damping=0.3)
    # elastic shift of the tangential springs only: far below a voxel, and not growing
    assert np.max(np.abs(x)) < 1e-3 * 1e-3 / 20
    assert abs(x[-1]) < 1.5 * np.max(np.abs(x[:50]))
    t, x, v = _pressed_block(block, 1.5 * mu * normal, damping=0.0)
    accel = np.polyfit(t[20:], v[20:], 1)[0]
    assert accel == pytest.approx(0.5 * mu * normal / block.mass, rel=0.05)
    assert x[-1] > 100 * 1e-3 * 1e-3 / 20


# ---------------------------------------------------------------------------------------
# checks and errors
# ---------------------------------------------------------------------------------------


def test_fixed_time_step_above_stable_is_refused(sphere):
    """dt_mode="fixed": a dt above safety × the critical-step bound is refused before the run, with both numbers."""
    from idem_yade.mechanics.contact import critical_timestep

    dt_c = critical_timestep([sphere], 7e6, 7e6)
    scene = Scene(dt=0.6 * dt_c, dt_mode="fixed", dt_safety=0.5)
    scene.add_body(sphere)
    assert Engine(Scene(dt=1e-12, dt_mode="fixed")).critical_timestep() == math.inf  # no bodies
    with pytest.raises(ValueError) as err:
        Engine(scene)
    msg = str(err.value)
    numbers = [float(s) for s in re.findall(r"([\d.]+e[-+]\d+) s", msg)]
    assert numbers[0] == pytest.approx(0.6 * dt_c, rel=1e-3) and numbers[1] == pytest.approx(0.5 * dt_c, rel=1e-3)
    assert "allow_large_dt" in msg and "adaptive" in msg
    engine = Engine(scene, allow_large_dt=True)
    assert engine.dt_critical == pytest.approx(dt_c, rel=1e-12)
    # just below is accepted; the adaptive mode refuses nothing (it lowers the step itself)
    scene = Scene(dt=0.49 * dt_c, dt_mode="fixed", dt_safety=0.5)
    scene.add_body(sphere)
    Engine(scene)
    scene = Scene(dt=100 * dt_c)
    scene.add_body(sphere)
    assert Engine(scene).dt == 100 * dt_c
    for kw, name in (({"dt_mode": "free"}, "dt_mode"), ({"dt_safety": 0.0}, "dt_safety"),
                     ({"dt_safety": 1.5}, "dt_safety")):
        with pytest.raises(ValueError, match=name):
            Scene(**kw)


def test_initial_overlap_is_reported(sphere):
    scene = Scene(dt=1e-9)
    a = scene.add_body(sphere, pos=(0.0, 0.0, 0.0))
    b = scene.add_body(sphere, pos=(0.0, 0.0, 0.9 * sphere.equivalent_diameter))
    with pytest.raises(ValueError, match=rf"body {a.id} and body {b.id}: \d\.\d+e-0\d m deep"):
        Engine(scene)
    engine = Engine(scene, allow_overlap=True)
    (ov,) = engine.initial_overlaps
    assert (ov.a, ov.b) == (a.id, b.id) and ov.depth > 0.05 * sphere.equivalent_diameter


def test_bad_input_is_refused(sphere):
    scene = Scene(dt=1e-9)
    with pytest.raises(ValueError, match="pos"):
        scene.add_body(sphere, pos=(0.0, np.nan, 0.0))
    with pytest.raises(ValueError, match="quat"):
        scene.add_body(sphere, quat=(1.0, 1.0, 0.0, 0.0))
    light = ImageParticle.from_mask(grains.sphere(8), H, density=2650.0)
    light.mass = 0.0
    with pytest.raises(ValueError, match="mass"):
        scene.add_body(light)
    with pytest.raises(ValueError, match="kn"):
        Material(kn=-7e6)
    with pytest.raises(ValueError, match="ks"):
        ContactParams(ks=-1.0)
    with pytest.raises(ValueError, match="damping"):
        Scene(damping=1.0)
    with pytest.raises(ValueError, match="dt"):
        Scene(dt=-1e-9)
    body = scene.add_body(sphere)
    engine = Engine(scene)
    engine.pos[0, 2] = np.nan  # a blown-up state is caught at the next step
    with pytest.raises(ValueError, match=f"body {body.id}"):
        engine.step()


def test_scene_ids_are_never_reused(sphere):
    scene = Scene()
    a = scene.add_body(sphere)
    w = scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 2.0))
    np.testing.assert_allclose(w.normal, [0.0, 0.0, 1.0])
    scene.remove_body(a.id)
    b = scene.add_body(sphere)
    assert len({a.id, w.id, b.id}) == 3 and b.id > w.id
    with pytest.raises(ValueError, match="never reused"):
        scene.add_body(sphere, id=a.id)
    c = scene.add_body(sphere, id=10)
    assert scene.add_body(sphere).id == 11
    new = scene.replace_body(c.id, [dict(particle=sphere, pos=(1.0, 0.0, 0.0)), dict(particle=sphere)])
    assert [n.id for n in new] == [12, 13] and c.id not in scene.bodies
    with pytest.raises(KeyError):
        scene.remove_body(c.id)


# ---------------------------------------------------------------------------------------
# run loop, hook, walls
# ---------------------------------------------------------------------------------------


def test_run_hook_can_replace_bodies(sphere, capsys):
    small = ImageParticle.from_mask(grains.sphere(12), H, density=2650.0)
    r = sphere.bounding_radius
    scene = Scene(gravity=(0.0, 0.0, -G), dt=5e-9, damping=0.2)
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), id=100)
    z_low = float(sphere.nodes[:, 2].min())
    first = scene.add_body(sphere, pos=(0.0, 0.0, -z_low - 1e-9), vel=(0.0, 0.0, -0.05))  # touching the floor
    other = scene.add_body(sphere, pos=(3 * r, 0.0, -z_low + 1e-6))
    engine = Engine(scene)
    calls = []

    def hook(eng):
        calls.append((eng.scene.step, eng.last_contacts.has_details))
        if len(calls) == 1:
            assert eng.last_contacts.patches(first.id).n == 1  # it touches the floor
        if len(calls) == 2:
            old = eng.scene.bodies[first.id]
            mass_before = old.mass
            off = np.array([0.3 * r, 0.0, 0.0])
            eng.scene.replace_body(first.id, [
                dict(particle=small, pos=old.pos - off, vel=old.vel, meta={"parent": first.id}),
                dict(particle=small, pos=old.pos + off, vel=old.vel, meta={"parent": first.id}),
            ])
            assert 2 * small.mass < mass_before
        if len(calls) == 4:
            return False
        return None

    done = engine.run(1000, callback=hook, every=60, progress=True)
    assert done == 240 and [c[0] for c in calls] == [60, 120, 180, 240]
    assert all(c[1] for c in calls)
    assert first.id not in scene.bodies and len(scene.bodies) == 3
    assert other.id in scene.bodies and min(set(scene.bodies) - {other.id}) > 100
    assert set(engine.ids.tolist()) == set(scene.bodies)
    assert all(b.meta.get("parent") == first.id for i, b in scene.bodies.items() if i != other.id)
    err = capsys.readouterr().err
    assert "steps/s" in err and "step 240" in err


def test_moving_wall_follows_its_velocity(sphere):
    scene = Scene(dt=5e-9, damping=0.0)
    z = sphere.nodes[:, 2]
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    z_top = z.max() - z.min() + 1e-6  # 1 µm above the grain, which rests on the floor
    top = scene.add_wall((0.0, 0.0, z_top), (0.0, 0.0, -1.0), velocity=(0.0, 0.0, -2.0))
    scene.add_body(sphere, pos=(0.0, 0.0, -z.min()))
    engine = Engine(scene)
    engine.run(400, progress=False)
    assert scene.walls[top.id].point[2] == pytest.approx(z_top - 2.0 * 400 * 5e-9, rel=1e-12)
    np.testing.assert_allclose(scene.walls[top.id].displacement, [0.0, 0.0, -2.0 * 400 * 5e-9], rtol=1e-9)
    assert engine.wall_force[1, 2] > 0.0  # the grain pushes the top wall up
    assert scene.time == pytest.approx(400 * 5e-9)


def test_fixed_body_moves_kinematically(sphere):
    scene = Scene(gravity=(0.0, 0.0, -G), dt=1e-9)
    b = scene.add_body(sphere, vel=(1.0, 0.0, 0.0), angvel=(0.0, 0.0, 1e3), fixed=True)
    engine = Engine(scene)
    engine.run(1000, progress=False)
    np.testing.assert_allclose(scene.bodies[b.id].pos, [1e-6, 0.0, 0.0], rtol=1e-10)
    np.testing.assert_allclose(scene.bodies[b.id].vel, [1.0, 0.0, 0.0])
    turned = quat_multiply(scene.bodies[b.id].quat, np.array([1.0, 0.0, 0.0, 0.0]))
    assert 2.0 * math.atan2(turned[3], turned[0]) == pytest.approx(1e-3, rel=1e-9)


def test_smaller_bodies_mid_run_warn_about_a_fixed_time_step(sphere, caplog):
    """Fragments lower the critical step; with a fixed dt, mid-run, that is logged, not raised (the run goes on)."""
    from idem_yade.mechanics.contact import critical_timestep

    scene = Scene(dt=0.9 * 0.5 * critical_timestep([sphere], 7e6, 7e6), dt_mode="fixed", dt_safety=0.5)
    a = scene.add_body(sphere)
    engine = Engine(scene)
    tiny = ImageParticle.from_mask(grains.sphere(6), H, density=2650.0)

    def hook(eng):
        if a.id in eng.scene.bodies:
            eng.scene.replace_body(a.id, [dict(particle=tiny)])

    with caplog.at_level("WARNING", logger="idem_yade.mechanics.integrator"):
        assert engine.run(10, callback=hook, every=5, progress=False) == 10
    assert "above the stable time step" in caplog.text
    assert 0.5 * engine.dt_critical < scene.dt


# ---------------------------------------------------------------------------------------
# the time step (issue 11)
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def chip():
    """A fragment-sized angular grain: 0.125 mm, 8 voxels of the paper's 48-voxel grain (2.7e-9 kg)."""
    return ImageParticle.from_mask(grains.angular_grain(8, angularity=0.6, seed=3), 0.75e-3 / 48, density=2650.0)


def _squeeze(chip, *, dt, dt_mode, travel=6e-6, speed=1.0, back=0.0, back_speed=10.0):
    """The chip between two plates, the top one coming down ``travel`` at ``speed`` (then going back
    up ``back`` at ``back_speed``, faster than the grain's rebound, so that it does not hit the plate again).

    No damping, μ = 0.4. Returns per step: time, dt used, kinetic energy, elastic energy
    of the springs, work of the top plate on the grain (J, trapezoid rule over the plate's
    steps: the force at both ends of each), and the engine.
    """
    scene = Scene(material=Material(mu=0.4), dt=dt, damping=0.0, dt_mode=dt_mode)
    z_lo, z_hi = chip.nodes[:, 2].min(), chip.nodes[:, 2].max()
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    scene.add_body(chip, pos=(0.0, 0.0, 1e-9 - z_lo))
    top = scene.add_wall((0.0, 0.0, z_hi - z_lo + 2e-9), (0.0, 0.0, -1.0), velocity=(0.0, 0.0, -speed))
    engine = Engine(scene, allow_large_dt=True)
    rows, work = [], 0.0
    f_last, move_last = np.zeros(3), np.zeros(3)  # the plate's force at the last step and its move after it
    for leg, t_end in (("down", travel / speed), ("up", travel / speed + back / back_speed)):
        if leg == "up":
            if back == 0.0:
                break
            engine.sync()
            top.velocity = np.array([0.0, 0.0, back_speed])
            engine.sync_from_scene()
        while scene.time < t_end:
            engine.step()
            dt_used = engine.dt
            f_now = -engine.wall_force[1]  # on the grain, at the plate's position before this step's move
            work += float(0.5 * (f_last + f_now) @ move_last)
            f_last, move_last = f_now, top.velocity * dt_used
            r = quat_to_matrix(engine.quat[0])
            wb = r.T @ engine.angvel[0]
            ke = 0.5 * chip.mass * float(engine.vel[0] @ engine.vel[0]) + 0.5 * float(wb @ (chip.inertia * wb))
            rows.append((scene.time, dt_used, ke, engine.last_contacts.elastic_energy, work))
            if not np.isfinite(ke) or len(rows) > 20000:
                return np.array(rows), engine
    return np.array(rows), engine


def test_a_squeezed_fragment_stays_stable_with_the_adaptive_step(chip):
    """A 0.125 mm chip squeezed 6 µm between plates with an upper bound of 50 ns on the step.

    Adaptive: the step drops to what the deepening contact needs (a few ns, never above
    0.7 of its critical step) and goes back to 50 ns once the plate has left; the energy of
    the grain (kinetic + springs) never exceeds the work of the plate (no damping: they
    differ by the friction's dissipation and the leapfrog's bounded error, measured at
    most 2.6e-4 of the work, when the plate leaves at 10 m/s; asserted 1e-3). The same
    run at a fixed 50 ns step blows up within a few steps of contact (to ~1e57 J).
    """
    rows, engine = _squeeze(chip, dt=5e-8, dt_mode="adaptive", back=20e-6)
    t, dt, ke, el, work = rows.T
    assert work.max() > 1e-5  # J: the plate did work
    assert np.all(ke + el <= work + 1e-3 * work.max())
    assert ke[-1] > 0.0 and el[-1] == 0.0  # it left the plates with its rebound, nothing stored
    assert dt.min() < 0.2 * 5e-8  # lowered when the contact needed it
    assert dt[-1] == 5e-8  # and back at the bound once the plate is off
    assert np.all(dt <= 5e-8)
    with np.errstate(over="ignore", invalid="ignore"):
        fixed, _ = _squeeze(chip, dt=5e-8, dt_mode="fixed")
    assert not np.isfinite(fixed[-1, 2]) or fixed[-1, 2] > 100 * max(fixed[:, 4].max(), 1e-12)


def test_the_time_step_in_force_is_in_the_time_series(chip, tmp_path):
    """Simulation + Recorder: the series' dt, dt_min and dt_max are the engine's steps (s)."""
    import h5py

    from idem_yade.hosts.standalone import StandaloneHost
    from idem_yade.results.output import Recorder
    from idem_yade.runner import Simulation

    scene = Scene(material=Material(mu=0.4), dt=5e-8, damping=0.0)
    z_lo, z_hi = chip.nodes[:, 2].min(), chip.nodes[:, 2].max()
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    scene.add_body(chip, pos=(0.0, 0.0, 1e-9 - z_lo), meta={"parent": -1, "original": 0})
    scene.add_wall((0.0, 0.0, z_hi - z_lo + 2e-9), (0.0, 0.0, -1.0), velocity=(0.0, 0.0, -1.0))
    host = StandaloneHost(scene)
    seen = []
    with Recorder(tmp_path / "out", params={"dt": 5e-8}, h5_every=100, vtk_every=None, shapes=False) as rec:
        sim = Simulation(host, 1500, output_every=100, recorder=rec)
        sim.run()
        seen.append(host.dt)
    with h5py.File(tmp_path / "out" / "timeseries.h5") as f:
        dt, lo, hi = (f["series"][k][:] for k in ("dt", "dt_min", "dt_max"))
        steps = f["series/step"][:]
        time = f["series/time"][:]
    assert steps[-1] == 1500 and dt[-1] == seen[0]
    assert dt[0] == 5e-8 and dt.min() < 0.2 * 5e-8  # the contact lowered it
    assert np.all(lo[1:] <= dt[1:]) and np.all(dt[1:] <= hi[1:]) and np.all(hi <= 5e-8)
    assert time[-1] < 1500 * 5e-8  # the time advanced by the steps taken
    assert time[-1] == pytest.approx(scene.time)


# ---------------------------------------------------------------------------------------
# contacts in the engine (issue 11)
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("mu_wall", [0.0, 0.15, 2.0])
def test_walls_mu_acts_in_the_standalone_engine(sphere, mu_wall):
    """A sphere pressed on a wall by 1 N; the wall then slides under it at 1 m/s: the nodes slip,
    and the wall's friction is μ_wall times the normal force, whatever the grains' μ (0.4)."""
    quat, z_low, _, _ = _resting_state(sphere, most_stable=True)
    scene = Scene(material=Material(mu=0.4, mu_wall=mu_wall), dt=5e-9, damping=0.3)
    floor = scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    scene.add_body(sphere, pos=(0.0, 0.0, -z_low), quat=quat, force=(0.0, 0.0, -1.0))
    engine = Engine(scene)
    assert engine.params.wall_friction == mu_wall
    engine.run(4000, progress=False)
    engine.sync()
    floor.velocity = np.array([1.0, 0.0, 0.0])
    engine.sync_from_scene()
    engine.step(50)
    f = -engine.wall_force[0]  # on the sphere
    assert f[2] == pytest.approx(1.0, rel=0.3)  # (the friction's torque rocks it a little)
    # (within 1 %: as it rocks, a node just come into contact has not loaded its spring to the cap yet)
    assert np.hypot(f[0], f[1]) == pytest.approx(mu_wall * f[2], rel=0.01, abs=1e-15)
    assert f[0] >= 0.0  # dragged along


def test_walls_mu_of_a_setup_reaches_the_engine_and_negative_is_refused():
    from idem_yade.experiments.setups import SingleSphereSetup, ThreeParticleSetup

    scene = SingleSphereSetup(grain_voxels=12, walls_mu=0.1).build()
    assert scene.material.mu_wall == 0.1
    assert Engine(scene).params.wall_friction == 0.1
    assert Engine(ThreeParticleSetup(grain_voxels=12).build()).params.wall_friction == 0.4
    for cls in (SingleSphereSetup, ThreeParticleSetup):
        with pytest.raises(ValueError, match="walls_mu"):
            cls(walls_mu=-1.0)
    with pytest.raises(ValueError, match="mu_wall"):
        Material(mu_wall=-0.5)
    with pytest.raises(ValueError, match="stiffness"):
        SingleSphereSetup(stiffness="per_voxel")


def test_head_on_cubes_touch_for_pi_sqrt_m_star_over_k():
    """Two 1 mm cubes meeting face to face at 1 cm/s, no damping: the contact lasts π √(m*/k) within 3 %,
    m* = m/2 and k the pair's stiffness, F/δ of the two cubes pressed together statically.

    The cubes' fields are not smoothed, so their faces are flat to round-off and the law
    is linear. k is K Σ w_p over one face's flat nodes (half from each cube's nodes) within
    5 %. Measured: 1.6 % longer, the same at 4× smaller steps: a few nodes at the rims
    push a little sideways and off-centre, and the cubes leave turning slowly. Since
    issue 27 2.2 % longer: the force is the gradient of ½ k D², ``k D |∇D|``, and at the
    rims the trilinear gradient of the unsmoothed field reaches 1.22 (21 of 571 nodes)."""
    block = ImageParticle.from_mask(np.ones((20, 20, 20), dtype=bool), 1e-3 / 20, density=2650.0, smoothing=0.0)
    q = matrix_to_quat(block.axes)
    z = (block.nodes @ quat_to_matrix(q).T)[:, 2]
    scene = Scene(material=Material(mu=0.0), dt=1e-9, damping=0.0)
    v = 0.01
    a = scene.add_body(block, pos=(0.0, 0.0, -z.max() - 1e-11), quat=q, vel=(0.0, 0.0, v / 2))
    b = scene.add_body(block, pos=(0.0, 0.0, -z.min() + 1e-11), quat=q, vel=(0.0, 0.0, -v / 2))
    engine = Engine(scene)
    w = engine.model.node_weights(a.id)
    flat_top = z > z.max() - 1e-15
    assert flat_top.sum() > 50
    static = ContactModel(engine.params)
    static.add_body(0, block)
    static.add_body(1, block)
    d = 0.5e-9
    res = static.compute(static.ids, np.array([[0.0, 0.0, -z.max()], [0.0, 0.0, -z.min() - d]]), np.array([q, q]),
                         np.zeros((2, 3)), np.zeros((2, 3)), None, None, 1e-9)
    k = res.force[1, 2] / d
    assert k == pytest.approx(7e6 * w[flat_top].sum(), rel=0.05)  # K Σ w over one face
    duration = math.pi * math.sqrt(0.5 * block.mass / k)
    scene.dt = duration / 500
    engine.sync_from_scene()
    steps, max_nodes = 0, 0
    p0 = scene.momentum()
    for _ in range(5000):
        engine.step()
        c = engine.last_contacts
        if c.n_contact_nodes:
            steps += 1
            max_nodes = max(max_nodes, c.n_contact_nodes)
        elif steps:
            break
    assert max_nodes >= 2 * flat_top.sum()  # both faces' flat nodes
    assert steps * scene.dt == pytest.approx(duration, rel=0.03)
    engine.sync()
    np.testing.assert_allclose(scene.bodies[a.id].vel, [0.0, 0.0, -v / 2], atol=0.05 * v)  # velocities swapped
    assert np.linalg.norm(scene.momentum() - p0) < 1e-12 * block.mass * v


def _split_in_two(particle, pos, quat, fraction=0.5, direction=(1.0, 0.0, 0.0)):
    """Fragments of ``particle`` (placed at ``pos``, ``quat``) cut by a plane normal to the world
    ``direction``, at the ``fraction`` quantile of its voxels; the first fragment is the lower side."""
    from idem_yade.breakage.fracture import GrainVoxels
    from idem_yade.breakage.fragment import make_fragments

    grain = GrainVoxels.from_particle(particle)
    x = particle.grid_to_body(grain.points) @ quat_to_matrix(quat).T @ np.asarray(direction)
    labels = np.zeros(grain.mask.shape, dtype=np.int32)
    labels[tuple(grain.index.T)] = np.where(x < np.quantile(x, fraction), 1, 2)
    return make_fragments(particle, grain, labels, pos=pos, rot=quat_to_matrix(quat), vel=np.zeros(3),
                          angvel=np.zeros(3), strength=1e8, weibull_m=3.0)


def test_a_fragment_resting_under_shear_keeps_its_tangential_force(block):
    """A cube pressed on a wall by 100 N and pulled sideways by 10 N (static friction) breaks in
    two across its height; the lower fragment, which keeps the loaded face (and the loads), takes
    the wall's friction over at once.

    The first step after the breakage transmits the pull within 1 % (the springs of the
    parent's face nodes go on), and 400 steps later the fragment still holds, having moved
    less than 1e-3 voxel. Restarting the histories (remove and add) transmits nothing at
    the first step. (A cut through the loaded face itself loses the springs of the nodes
    near the cut, and the re-smoothed field of a fragment shifts its face by about a
    nanometre, as much as the overlap: tests/test_contact.py checks the inheritance node
    by node.)"""
    q = matrix_to_quat(block.axes)
    z_low = float((block.nodes @ quat_to_matrix(q).T)[:, 2].min())
    pull, press = 10.0, 100.0  # N
    transmitted = {}
    for inherit in (True, False):
        scene = Scene(dt=2e-9, damping=0.3)
        scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
        b = scene.add_body(block, pos=(0.0, 0.0, -z_low), quat=q, force=(pull, 0.0, -press))
        engine = Engine(scene)
        engine.run(6000, progress=False)
        assert engine.wall_force[0, 0] == pytest.approx(pull, rel=1e-3)  # the wall holds it (it is pulled along)
        engine.sync()
        body = scene.bodies[b.id]
        low, high = _split_in_two(block, body.pos, body.quat, 0.5, direction=(0.0, 0.0, 1.0))
        meta = {"parent": b.id} if inherit else {}
        new = scene.replace_body(b.id, [
            dict(particle=low.particle, pos=low.pos, quat=matrix_to_quat(low.rot), meta=meta,
                 force=(pull, 0.0, -press)),
            dict(particle=high.particle, pos=high.pos, quat=matrix_to_quat(high.rot), meta=meta)])
        engine.step()
        transmitted[inherit] = engine.wall_force[0, 0]
        if inherit:
            x0 = scene.bodies[new[0].id].pos[0]
            engine.step(400)
            engine.sync()
            # (unheld, the pull would slide it 2 µm in that time; the springs settle by a few nm,
            # the wall's force ringing about the pull by about 1 %)
            assert abs(scene.bodies[new[0].id].pos[0] - x0) < 1e-3 * block.voxel_size
            assert engine.wall_force[0, 0] == pytest.approx(pull, rel=0.02)
    assert transmitted[True] == pytest.approx(pull, rel=0.01)
    assert abs(transmitted[False]) < 0.01 * pull


def test_a_sliding_block_s_friction_is_unchanged_by_a_breakage_elsewhere(block, sphere):
    """A block sliding on the wall (pulled by 1.5 μ N) beside a resting sphere; the sphere is
    replaced by two fragments mid-run. The block's contact force, step by step, is the same to the
    last bit as in the run where nothing breaks."""
    q = matrix_to_quat(block.axes)
    z_low = float((block.nodes @ quat_to_matrix(q).T)[:, 2].min())
    runs = []
    for breaks in (False, True):
        scene = Scene(dt=2e-9, damping=0.0)
        scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
        blk = scene.add_body(block, pos=(0.0, 0.0, -z_low - 1e-9), quat=q, force=(0.6, 0.0, -1.0))
        s_low = float(sphere.nodes[:, 2].min())
        sph = scene.add_body(sphere, pos=(3e-3, 0.0, -s_low - 1e-9), force=(0.0, 0.0, -1.0))
        engine = Engine(scene)
        forces = []
        for k in range(300):
            if breaks and k == 100:
                engine.sync()
                s = scene.bodies[sph.id]
                frags = _split_in_two(sphere, s.pos, s.quat)
                scene.replace_body(sph.id, [dict(particle=f.particle, pos=f.pos, quat=matrix_to_quat(f.rot),
                                                 meta={"parent": sph.id}) for f in frags])
            engine.step()
            row = int(np.flatnonzero(engine.ids == blk.id)[0])
            forces.append(engine.last_contacts.force[row].copy())
        runs.append(np.array(forces))
    assert np.abs(runs[0][100:, 0]).min() > 0.1  # N: friction acts on it when the sphere breaks, and after
    np.testing.assert_array_equal(runs[1], runs[0])


def test_a_run_reaches_its_end_time_when_the_step_comes_down(chip):
    """Simulation(end_time=...): the chip squeezed for 3 µs with an upper bound of 50 ns: 60 steps
    at the bound, many more at the adaptive step; the run goes on until 3 µs exactly (the
    experiments pass the top wall's travel time, so it travels its whole target displacement)."""
    from idem_yade.hosts.standalone import StandaloneHost
    from idem_yade.runner import Simulation

    scene = Scene(material=Material(mu=0.4), dt=5e-8, damping=0.0)
    z_lo, z_hi = chip.nodes[:, 2].min(), chip.nodes[:, 2].max()
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    scene.add_body(chip, pos=(0.0, 0.0, 1e-9 - z_lo))
    scene.add_wall((0.0, 0.0, z_hi - z_lo + 2e-9), (0.0, 0.0, -1.0), velocity=(0.0, 0.0, -1.0))
    host = StandaloneHost(scene)
    sim = Simulation(host, 60, output_every=10, end_time=3e-6)
    sim.run()
    assert scene.time == pytest.approx(3e-6, rel=1e-9)  # the last step shortened to land on it
    assert scene.step > 200
    scene2 = Scene(material=Material(mu=0.4), dt=5e-8, damping=0.0)
    scene2.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    scene2.add_body(chip, pos=(0.0, 0.0, 1e-9 - z_lo))
    scene2.add_wall((0.0, 0.0, z_hi - z_lo + 2e-9), (0.0, 0.0, -1.0), velocity=(0.0, 0.0, -1.0))
    Simulation(StandaloneHost(scene2), 60, output_every=10).run()  # without: 60 steps, less time
    assert scene2.step == 60 and scene2.time < 0.5 * 3e-6


def test_host_kinetic_energy_from_arrays_is_the_sum_over_its_body_views(ellipsoid):
    """StandaloneHost.kinetic_energy (the engine's arrays, no views: the step after a breakage)
    equals ½ m v² + ½ ωᵦᵀ I ωᵦ summed over bodies(), for tumbling grains, before and after a change."""
    from idem_yade.hosts.base import views_kinetic_energy
    from idem_yade.hosts.standalone import StandaloneHost

    rng = np.random.default_rng(3)
    scene = Scene(dt=1e-9, damping=0.0)
    for k in range(3):
        scene.add_body(ellipsoid, pos=(3e-3 * k, 0.0, 0.0), quat=random_quat(rng, 1)[0],
                       vel=rng.normal(size=3), angvel=rng.normal(size=3) * 1e3)
    host = StandaloneHost(scene)
    host.advance(50, want_details=False)
    by_views = views_kinetic_energy(host.bodies())
    assert by_views > 0.0
    assert host.kinetic_energy() == pytest.approx(by_views, rel=1e-12)
    host.replace(next(iter(scene.bodies)), [])  # one grain fewer, the engine repacked
    assert len(host.bodies()) == 2
    assert host.kinetic_energy() == pytest.approx(views_kinetic_energy(host.bodies()), rel=1e-12)


def test_a_repack_keeps_the_engine_s_own_orientations_bit_for_bit(ellipsoid, sphere):
    # eight tumbling grains apart: after 200 steps the kernel's quaternions are unit only to a few
    # ulp; a repack (a body added: a breakage does the same) keeps them to the bit (renormalising
    # them changed their last bits and parted this engine from the YADE host, issue 27's comparison).
    # A quaternion set from outside, off unit by more than UNIT_QUAT_TOL, is still normalised.
    from idem_yade.mechanics.integrator import UNIT_QUAT_TOL

    scene = Scene(dt=1e-7, damping=0.0)
    r = ellipsoid.bounding_radius
    rng = np.random.default_rng(3)
    for k in range(8):
        scene.add_body(ellipsoid, pos=(3 * r * k, 0.0, 0.0), quat=random_quat(rng), angvel=rng.normal(size=3) * 2e3)
    engine = Engine(scene)
    engine.step(200)
    before = engine.quat.copy()
    norm = np.linalg.norm(before, axis=1, keepdims=True)
    assert np.any(before / norm != before)  # a renormalisation would change some of them
    assert np.all(np.abs(norm - 1.0) < 1e-15)
    engine.sync()
    scene.add_body(sphere, pos=(0.0, 5 * r, 0.0))
    engine.sync_from_scene()
    assert engine.quat.shape == (9, 4) and engine.quat[:8].tobytes() == before.tobytes()
    first = min(scene.bodies)
    q = scene.bodies[first].quat.copy()
    scene.bodies[first].quat = q * (1.0 + 100 * UNIT_QUAT_TOL)
    engine.sync_from_scene()
    assert np.linalg.norm(engine.quat[0]) == pytest.approx(1.0, abs=1e-15)
    assert engine.quat[0] == pytest.approx(q, abs=1e-15)
