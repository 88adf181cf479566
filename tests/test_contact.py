"""Node-to-surface contacts (idem_yade.mechanics.contact): the law, its numpy reference, action = reaction, details, errors,
the law's independence of the node spacing and resolution, the tangential history's rotation and inheritance, energies."""

import math

import numpy as np
import pytest

from idem_yade.particles import grains
from idem_yade.mechanics.contact_numpy import ContactModelNumpy
from idem_yade.mechanics._contact_kernel import _spring
from idem_yade.mechanics.contact import (REFERENCE_NODE_AREA, ContactModel, ContactParams, critical_timestep,
                                         effective_mass, node_areas)
from idem_yade.particles.frames import matrix_to_quat, quat_from_axis_angle, quat_multiply, quat_to_matrix, random_quat
from idem_yade.particles.particle import ImageParticle

H = 1e-3 / 24  # m: a 1 mm sphere is 24 voxels across


@pytest.fixture(scope="module")
def sphere():
    return ImageParticle.from_mask(grains.sphere(24), H, density=2650.0)


@pytest.fixture(scope="module")
def angular():
    return [
        ImageParticle.from_mask(grains.angular_grain(22, angularity=0.6, elongation=1.3, seed=s), H, density=2650.0)
        for s in range(3)
    ]


def _stack_state(rng, parts):
    """Three grains stacked along z with deep random overlaps, random velocities; two walls."""
    quat = random_quat(rng, 3)
    pos = np.zeros((3, 3))
    r = np.array([p.bounding_radius for p in parts])
    pos[:, 2] = [0.65 * r[0], 0.65 * r[0] + 0.7 * (r[0] + r[1]), 0.65 * r[0] + 0.7 * (r[0] + 2 * r[1] + r[2])]
    pos[:, :2] = rng.normal(scale=0.05 * r.mean(), size=(3, 2))
    vel = rng.normal(scale=0.05, size=(3, 3))
    angvel = rng.normal(scale=100.0, size=(3, 3))
    wall_pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, pos[2, 2] + 0.65 * r[2]]])
    wall_vel = np.array([[0.01, 0.0, 0.0], [0.0, 0.0, -0.05]])
    return pos, quat, vel, angvel, wall_pos, wall_vel


def _both_models(parts, params):
    fast, ref = ContactModel(params), ContactModelNumpy(params)
    for model in (fast, ref):
        for k, p in enumerate(parts):
            model.add_body(10 + k, p)
        model.add_wall(20, (0.0, 0.0, 1.0))
        model.add_wall(21, (0.0, 0.0, -1.0))
    return fast, ref


@pytest.mark.parametrize("seed, skin, stiffness", [(0, None, "per_area"), (1, None, "per_node"), (2, 1e-9, "per_area")])
def test_numba_kernel_matches_numpy_reference(angular, seed, skin, stiffness):
    """Random stacks, 12 steps of motion (histories build, turn, spin and cap): numba == numpy to 1e-10,
    forces, torques, energies, node stiffness sums and the critical step."""
    rng = np.random.default_rng(seed)
    fast, ref = _both_models(angular, ContactParams(mu=0.4, skin=skin, stiffness=stiffness))
    pos, quat, vel, angvel, wall_pos, wall_vel = _stack_state(rng, angular)
    dt = 2e-7
    slipped = False
    for _ in range(12):
        a = fast.compute(fast.ids, pos, quat, vel, angvel, wall_pos, wall_vel, dt)
        b = ref.compute(ref.ids, pos, quat, vel, angvel, wall_pos, wall_vel, dt)
        slipped = slipped or b.friction_dissipation > 0.0
        assert a.n_contact_nodes == b.n_contact_nodes > 50
        scale_f = np.abs(b.force).max()
        np.testing.assert_allclose(a.force, b.force, rtol=0, atol=1e-10 * scale_f)
        np.testing.assert_allclose(a.torque, b.torque, rtol=0, atol=1e-10 * np.abs(b.torque).max())
        np.testing.assert_allclose(a.wall_force, b.wall_force, rtol=0, atol=1e-10 * scale_f)
        assert a.max_overlap == pytest.approx(b.max_overlap, rel=1e-12)
        assert a.elastic_energy == pytest.approx(b.elastic_energy, rel=1e-10) and a.elastic_energy > 0.0
        assert a.friction_dissipation == pytest.approx(b.friction_dissipation, rel=1e-9, abs=1e-12 * b.elastic_energy)
        assert a.dt_critical == pytest.approx(b.dt_critical, rel=1e-12)
        np.testing.assert_allclose(fast.body_stiffness(), ref.body_stiffness, rtol=1e-12)
        # move: bodies and walls drift, bodies turn (several voxels over the run)
        pos = pos + vel * 20 * dt
        wall_pos = wall_pos + wall_vel * dt
        turn = quat_from_axis_angle(angvel, np.linalg.norm(angvel, axis=1) * 20 * dt)
        quat = quat_multiply(turn, quat)
    assert slipped  # some nodes slid (the Coulomb branch and its dissipation were compared)
    if skin is not None:
        assert fast.n_rebuilds > 5  # the tiny skin rebuilt the pair list, histories carried over


def test_action_equals_reaction(angular):
    """Forces of each node spring act on both bodies: totals cancel to 1e-12, so do moments about any point."""
    rng = np.random.default_rng(5)
    model = ContactModel(ContactParams(mu=0.4))
    model.add_body(0, angular[0])
    model.add_body(1, angular[1])
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.6 * (angular[0].bounding_radius + angular[1].bounding_radius)]])
    quat = random_quat(rng, 2)
    vel = rng.normal(scale=0.1, size=(2, 3))
    angvel = rng.normal(scale=300.0, size=(2, 3))
    for _ in range(5):  # with tangential histories
        res = model.compute(model.ids, pos, quat, vel, angvel, None, None, 1e-7)
    fmax = np.abs(res.force).max()
    assert res.n_contact_nodes > 20 and fmax > 0.0
    np.testing.assert_allclose(res.force[0] + res.force[1], 0.0, atol=1e-12 * fmax)
    lever = angular[0].bounding_radius
    moment = res.torque.sum(axis=0) + np.cross(pos, res.force).sum(axis=0)
    np.testing.assert_allclose(moment, 0.0, atol=1e-12 * fmax * lever)


def test_both_directions_contribute_symmetrically(sphere):
    """Two equal spheres in point symmetry: nodes of 1 in 0 and nodes of 0 in 1 give the same push."""
    q0 = random_quat(np.random.default_rng(8))
    q1 = quat_multiply(np.array([0.0, 1.0, 0.0, 0.0]), q0)  # the 180° turn about x that swaps the two
    d = 0.9 * sphere.equivalent_diameter
    pos = np.array([[0.0, 0.0, -d / 2], [0.0, 0.0, d / 2]])
    model = ContactModel(ContactParams(mu=0.0))
    model.add_body(0, sphere)
    model.add_body(1, sphere)
    res = model.compute(model.ids, pos, np.array([q0, q1]), np.zeros((2, 3)), np.zeros((2, 3)), None, None, 1e-9,
                        want_details=True)
    rec_int, rec_flt = res._records[0], res._records[1]
    on1_from_nodes_of_1 = rec_flt[rec_int[:, 0] == 1, :3].sum(axis=0)  # nodes of 1 in the field of 0
    on1_from_nodes_of_0 = -rec_flt[rec_int[:, 0] == 0, :3].sum(axis=0)  # nodes of 0 in the field of 1
    assert np.sum(rec_int[:, 0] == 1) == np.sum(rec_int[:, 0] == 0) > 3
    # the 180° turn maps (fx, fy, fz) -> (fx, -fy, -fz); the force on 1 from 0's nodes is minus that image
    mirrored = np.array([-1.0, 1.0, 1.0]) * on1_from_nodes_of_1
    np.testing.assert_allclose(on1_from_nodes_of_0, mirrored, atol=1e-9 * np.abs(on1_from_nodes_of_1).max())
    assert on1_from_nodes_of_1[2] > 0.0  # repulsive


@pytest.mark.parametrize("stiffness", ["per_area", "per_node"])
def test_sphere_on_wall_overlap_matches_geometry(sphere, stiffness):
    """Every node behind the plane is one spring K w_p depth (w_p = a_p / a_ref, or 1 per node); nothing else touches."""
    rng = np.random.default_rng(2)
    quat = random_quat(rng)
    rot = quat_to_matrix(quat)
    z_nodes = (sphere.nodes @ rot.T)[:, 2]
    depth = 0.3 * H
    pos = np.array([[0.0, 0.0, -z_nodes.min() - depth]])
    kn = 7e6
    model = ContactModel(ContactParams(kn=kn, mu=0.4, stiffness=stiffness))
    model.add_body(3, sphere)
    model.add_wall(4, (0.0, 0.0, 1.0))
    res = model.compute(model.ids, pos, quat[None], np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)),
                        np.zeros((1, 3)), 1e-9, want_details=True)
    behind = -(pos[0, 2] + z_nodes)
    w = model.node_weights(3)[behind > 0.0]
    behind = behind[behind > 0.0]
    if stiffness == "per_area":
        np.testing.assert_allclose(w, node_areas(sphere)[-(pos[0, 2] + z_nodes) > 0.0] / REFERENCE_NODE_AREA,
                                   rtol=1e-14)
    else:
        np.testing.assert_array_equal(w, 1.0)
    assert res.n_contact_nodes == behind.size >= 3
    assert res.max_overlap == pytest.approx(depth, rel=1e-9)
    np.testing.assert_allclose(res.force[0], [0.0, 0.0, kn * (w * behind).sum()], rtol=1e-12,
                               atol=1e-12 * kn * depth)
    # the springs' elastic energy: ½ k_p δ_p² each (no tangential force yet)
    assert res.elastic_energy == pytest.approx(0.5 * kn * (w * behind**2).sum(), rel=1e-12)
    assert res.friction_dissipation == 0.0
    # the critical step of the body on its springs: sqrt(m* / Σ k_p)
    assert res.dt_critical == pytest.approx(math.sqrt(effective_mass(sphere) / (kn * w.sum())), rel=1e-12)
    np.testing.assert_allclose(res.wall_force[0], -res.force[0], rtol=1e-14)
    patches = res.patches(3)
    assert patches.n == 1 and patches.is_wall[0] and patches.other[0] == 4
    assert patches.n_nodes[0] == behind.size
    np.testing.assert_allclose(patches.force[0], res.force[0], rtol=1e-14)
    np.testing.assert_allclose(patches.normal[0], [0.0, 0.0, 1.0], atol=1e-14)
    assert patches.point[0, 2] < 0.0 and patches.max_overlap[0] == pytest.approx(depth)


def test_sphere_sphere_force_along_line_of_centres(sphere):
    """Overlapping spheres repel along the line joining their centres (within the node discreteness)."""
    rng = np.random.default_rng(4)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    r = sphere.equivalent_diameter / 2.0
    pos = np.array([[0.0, 0.0, 0.0], 2.0 * (r - 0.8 * H) * u])
    model = ContactModel(ContactParams(mu=0.0))
    model.add_body(0, sphere)
    model.add_body(1, sphere)
    res = model.compute(model.ids, pos, random_quat(rng, 2), np.zeros((2, 3)), np.zeros((2, 3)), None, None, 1e-9)
    f1 = res.force[1]
    assert f1 @ u > 0.0
    # node spacing 2 voxels on a 12-voxel radius: the patch normal is within a few degrees of the axis
    assert np.degrees(np.arccos(f1 @ u / np.linalg.norm(f1))) < 5.0


def test_tangential_spring_grows_then_slides(sphere):
    """A wall sliding under a pressed sphere: F_t per node = min(k ks v dt, μ kn δ) (history per node)."""
    quat = random_quat(np.random.default_rng(6))
    z = (sphere.nodes @ quat_to_matrix(quat).T)[:, 2]
    pos = np.array([[0.0, 0.0, -z.min() - 0.2 * H]])
    depth = -(pos[0, 2] + z)
    depth = depth[depth > 0.0]
    kn, ks, mu, v, dt = 7e6, 5e6, 0.3, 20.0, 1e-8  # 1 N per node per step, the caps are ~10 N
    model = ContactModel(ContactParams(kn=kn, ks=ks, mu=mu))
    model.add_body(0, sphere)
    model.add_wall(1, (0.0, 0.0, 1.0))
    w = model.node_weights(0)[-(pos[0, 2] + z) > 0.0]
    for k in range(1, 40):
        res = model.compute(model.ids, pos, quat[None], np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)),
                            np.array([[v, 0.0, 0.0]]), dt)
        ft = np.minimum(k * ks * w * v * dt, mu * kn * w * depth)
        expected = ft.sum()
        assert res.force[0, 0] == pytest.approx(expected, rel=1e-12)  # the wall drags the sphere along +x
        assert res.force[0, 1] == pytest.approx(0.0, abs=1e-12 * expected)
        # stored: ½ k_n δ² + F_t² / (2 k_s) per node
        stored = (0.5 * kn * w * depth**2 + ft**2 / (2 * ks * w)).sum()
        assert res.elastic_energy == pytest.approx(stored, rel=1e-12)
        # slip work this step: cap × the length each node slid under it (v dt once at the cap)
        cap, ksn = mu * kn * w * depth, ks * w
        slid = (np.maximum(k * ksn * v * dt - cap, 0.0) - np.maximum((k - 1) * ksn * v * dt - cap, 0.0)) / ksn
        assert res.friction_dissipation == pytest.approx((cap * slid).sum(), rel=1e-9, abs=1e-30)
    assert expected == pytest.approx(mu * res.force[0, 2], rel=1e-12)  # all nodes slide by the end


def test_history_turns_with_the_normal_and_spins_about_it():
    """Eq. 6 and the spin: the stored tangential force turns with the contact frame, magnitude kept.

    Tilt: a history (0, 0.3, 0) N on normal +z, the normal turned by 0.2 rad about x: the
    force is turned by the same rotation, (0, 0.3 cos 0.2, −0.3 sin 0.2). Spin: with a mean
    angular velocity ω about the normal, it turns by 2 atan(ω dt / 2) about it (the Cayley
    form of a rotation by ω dt).
    """
    zero6 = np.zeros(2)
    hist = np.array([[0.0, 0.3, 0.0, 0.0, 0.0, 1.0]])
    stamp = np.array([4], dtype=np.int64)
    a = 0.2
    n = np.array([0.0, -math.sin(a), math.cos(a)])  # +z turned by 0.2 rad about +x
    f = np.array(_spring(hist, stamp, 0, 5, True, n[0], n[1], n[2], 1e-6, 0.0, 0.0, 0.0, 7e6, 7e6, 0.4, 1e-9,
                         0.0, 0.0, 0.0, zero6))
    ft = f - 7e6 * 1e-6 * n
    np.testing.assert_allclose(ft, [0.0, 0.3 * math.cos(a), 0.3 * math.sin(a)], rtol=0, atol=1e-15)
    assert ft @ n == pytest.approx(0.0, abs=1e-15)
    np.testing.assert_allclose(hist[0, :3], ft, rtol=1e-14)
    np.testing.assert_allclose(hist[0, 3:], n, rtol=1e-14)  # the frame it was turned to
    assert stamp[0] == 5
    # spin about the (unchanged) normal
    w, dt = 3.0e5, 1e-6  # rad/s, s: 0.3 rad in the step
    f = np.array(_spring(hist, stamp, 0, 6, True, n[0], n[1], n[2], 1e-6, 0.0, 0.0, 0.0, 7e6, 7e6, 0.4, dt,
                         w * n[0], w * n[1], w * n[2], zero6))
    turn = 2.0 * math.atan(0.5 * w * dt)
    e1 = np.array([0.0, math.cos(a), math.sin(a)])
    np.testing.assert_allclose(f - 7e6 * 1e-6 * n, 0.3 * (math.cos(turn) * e1 + math.sin(turn) * np.cross(n, e1)),
                               rtol=0, atol=1e-15)
    # a node out of contact at the previous step starts from zero
    f = np.array(_spring(hist, stamp, 0, 8, True, 0.0, 0.0, 1.0, 1e-6, 0.0, 0.0, 0.0, 7e6, 7e6, 0.4, 1e-9,
                         0.0, 0.0, 0.0, zero6))
    np.testing.assert_allclose(f, [0.0, 0.0, 7.0], rtol=1e-14)


def test_remove_body_drops_its_histories(sphere):
    z = sphere.nodes[:, 2]
    pos = np.array([[0.0, 0.0, -z.min() - 0.2 * H]])
    quat = np.array([[1.0, 0.0, 0.0, 0.0]])
    model = ContactModel(ContactParams())
    model.add_body(0, sphere)
    model.add_wall(1, (0.0, 0.0, 1.0))
    args = (np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), np.array([[0.1, 0.0, 0.0]]), 1e-8)
    first = model.compute(model.ids, pos, quat, *args).force[0, 0]
    second = model.compute(model.ids, pos, quat, *args).force[0, 0]
    assert second == pytest.approx(2.0 * first, rel=1e-12)
    model.remove_body(0)
    model.add_body(2, sphere)
    again = model.compute(model.ids, pos, quat, *args).force[0, 0]
    assert again == pytest.approx(first, rel=1e-12)


def test_many_bodies_use_the_tree_broad_phase():
    """70 small grains (cKDTree broad phase) give the reference's forces."""
    rng = np.random.default_rng(11)
    h = 1e-4
    parts = [ImageParticle.from_mask(grains.angular_grain(10, seed=s), h, density=2650.0) for s in range(4)]
    n = 70
    side = 5
    pos = np.array([(i % side, (i // side) % side, i // side**2) for i in range(n)], dtype=float) * 0.9e-3
    pos += rng.normal(scale=0.05e-3, size=pos.shape)
    quat = random_quat(rng, n)
    vel = rng.normal(scale=0.01, size=(n, 3))
    angvel = rng.normal(scale=10.0, size=(n, 3))
    fast, ref = ContactModel(), ContactModelNumpy()
    for model in (fast, ref):
        for i in range(n):
            model.add_body(i, parts[i % 4])
    for _ in range(2):
        a = fast.compute(fast.ids, pos, quat, vel, angvel, None, None, 1e-7)
        b = ref.compute(ref.ids, pos, quat, vel, angvel, None, None, 1e-7)
    assert a.n_contact_nodes == b.n_contact_nodes > 100
    np.testing.assert_allclose(a.force, b.force, rtol=0, atol=1e-10 * np.abs(b.force).max())
    np.testing.assert_allclose(a.torque, b.torque, rtol=0, atol=1e-10 * np.abs(b.torque).max())
    assert a.n_pairs < n * (n - 1) // 2 // 4  # far pairs were never candidates


def test_rows_in_any_order(angular):
    rng = np.random.default_rng(9)
    state = _stack_state(rng, angular)
    model = ContactModel()
    for k, p in enumerate(angular):
        model.add_body(10 + k, p)
    model.add_wall(20, (0.0, 0.0, 1.0))
    model.add_wall(21, (0.0, 0.0, -1.0))
    pos, quat, vel, angvel, wall_pos, wall_vel = state
    a = model.compute(model.ids, pos, quat, vel, angvel, wall_pos, wall_vel, 1e-9)
    model.reset_history()
    perm = np.array([2, 0, 1])
    b = model.compute(model.ids[perm], pos[perm], quat[perm], vel[perm], angvel[perm], wall_pos, wall_vel, 1e-9)
    np.testing.assert_array_equal(b.ids, model.ids[perm])
    np.testing.assert_allclose(b.force, a.force[perm], rtol=1e-13, atol=1e-13 * np.abs(a.force).max())
    np.testing.assert_allclose(b.wall_force, a.wall_force, rtol=1e-13)


def test_node_forces_and_patches_add_up(angular):
    rng = np.random.default_rng(12)
    model = ContactModel()
    for k, p in enumerate(angular):
        model.add_body(10 + k, p)
    model.add_wall(20, (0.0, 0.0, 1.0))
    model.add_wall(21, (0.0, 0.0, -1.0))
    pos, quat, vel, angvel, wall_pos, wall_vel = _stack_state(rng, angular)
    for _ in range(3):
        res = model.compute(model.ids, pos, quat, vel, angvel, wall_pos, wall_vel, 1e-8, want_details=True)
    total_nodes = 0
    for row, bid in enumerate(model.ids):
        nf = res.node_forces(bid)
        np.testing.assert_allclose(nf.force.sum(axis=0), res.force[row], rtol=1e-11, atol=1e-11 * np.abs(res.force).max())
        np.testing.assert_allclose(np.cross(nf.point - pos[row], nf.force).sum(axis=0), res.torque[row],
                                   rtol=1e-10, atol=1e-10 * np.abs(res.torque).max())
        np.testing.assert_allclose(np.linalg.norm(nf.normal, axis=1), 1.0, rtol=1e-13)
        assert np.all(np.einsum("ij,ij->i", nf.force, nf.normal) > 0.0)  # normal points into this body
        pt = res.patches(bid)
        np.testing.assert_allclose(pt.force.sum(axis=0), res.force[row], rtol=1e-11, atol=1e-11 * np.abs(res.force).max())
        assert pt.n_nodes.sum() == nf.n
        assert len(set(pt.other.tolist())) == pt.n  # one patch per touching body or wall
        assert set(pt.other[pt.is_wall].tolist()) <= {20, 21}
        assert np.all(np.diff(np.linalg.norm(pt.force, axis=1)) <= 0.0)  # strongest first
        for k in range(pt.n):
            sel = nf.other == pt.other[k]
            w = np.linalg.norm(nf.force[sel], axis=1)
            np.testing.assert_allclose(pt.point[k], (nf.point[sel] * w[:, None]).sum(axis=0) / w.sum(), rtol=1e-12)
        total_nodes += nf.n
    # a body-body node is listed on both bodies, a wall node once
    n_wall = sum(int(res.node_forces(b).is_wall.sum()) for b in model.ids)
    assert total_nodes == 2 * res.n_contact_nodes - n_wall
    pairs = res.pairs()
    assert {tuple(p) for p in pairs.tolist()} >= {(10, 11), (11, 12), (10, 20), (12, 21)}
    plain = model.compute(model.ids, pos, quat, vel, angvel, wall_pos, wall_vel, 1e-8)
    with pytest.raises(ValueError, match="want_details"):
        plain.patches(10)


def test_overlaps_do_not_touch_histories(angular):
    rng = np.random.default_rng(13)
    pos, quat, vel, angvel, wall_pos, wall_vel = _stack_state(rng, angular)
    a, b = ContactModel(), ContactModel()
    for model in (a, b):
        for k, p in enumerate(angular):
            model.add_body(10 + k, p)
        model.add_wall(20, (0.0, 0.0, 1.0))
        model.add_wall(21, (0.0, 0.0, -1.0))
    found = a.overlaps(a.ids, pos, quat, wall_pos)
    assert {(o.a, o.b, o.b_is_wall) for o in found} >= {(10, 11, False), (11, 12, False), (10, 20, True), (12, 21, True)}
    assert all(o.depth > 0.0 and o.n_nodes > 0 for o in found)
    assert [o.depth for o in found] == sorted((o.depth for o in found), reverse=True)
    assert a.overlaps(a.ids, pos, quat, wall_pos, tolerance=1.0) == []
    ra = a.compute(a.ids, pos, quat, vel, angvel, wall_pos, wall_vel, 1e-8)
    rb = b.compute(b.ids, pos, quat, vel, angvel, wall_pos, wall_vel, 1e-8)
    np.testing.assert_array_equal(ra.force, rb.force)


def test_critical_timestep_bound_formula(sphere):
    """Every node in contact: sqrt(m* / (max(kn, ks) Σ w_p)), m* = (1/m + R²/I_min)⁻¹."""
    k = 7e6
    m_eff = 1.0 / (1.0 / sphere.mass + sphere.bounding_radius**2 / sphere.inertia.min())
    assert effective_mass(sphere) == pytest.approx(m_eff, rel=1e-14)
    w_area = node_areas(sphere).sum() / REFERENCE_NODE_AREA
    assert critical_timestep([sphere], k, k) == pytest.approx(math.sqrt(m_eff / (w_area * k)), rel=1e-14)
    assert critical_timestep([sphere], k, k, stiffness="per_node") == pytest.approx(
        math.sqrt(m_eff / (sphere.n_nodes * k)), rel=1e-14)
    model = ContactModel(ContactParams(kn=k, ks=2 * k))
    model.add_body(0, sphere)
    assert model.critical_timestep() == pytest.approx(critical_timestep([sphere], 2 * k), rel=1e-14)
    assert critical_timestep([], k) == math.inf
    with pytest.raises(ValueError, match="stiffness"):
        critical_timestep([sphere], -1.0)
    with pytest.raises(ValueError, match="per_volume"):
        critical_timestep([sphere], k, stiffness="per_volume")


def test_reference_area_is_a_node_of_the_papers_grain():
    """REFERENCE_NODE_AREA is the mean node area of a 0.75 mm sphere of 48 voxels at 2-voxel spacing,
    and the node areas add up to the grain's surface (4πR² within 1 %)."""
    d = 0.75e-3
    p = ImageParticle.from_mask(grains.sphere(48), d / 48, density=2650.0)
    a = node_areas(p)
    assert a.mean() == pytest.approx(REFERENCE_NODE_AREA, rel=1e-3)
    assert a.sum() == pytest.approx(math.pi * d**2, rel=0.01)
    assert np.all(a > 0.0)
    # there Table 1's K is the mean node stiffness
    model = ContactModel(ContactParams())
    model.add_body(0, p)
    assert model.node_weights(0).mean() == pytest.approx(1.0, rel=1e-3)


@pytest.mark.parametrize("voxels, spacing, moved", [(10, 1, 2), (48, 1, 32), (48, 2, 0)])
def test_every_node_has_its_share_of_the_surface(voxels, spacing, moved):
    """At node spacings down to one voxel every node carries a share of the surface (issue 27).

    A node without one has no stiffness: nothing pushes it out of a wall or a grain (the
    graded oedometer pack ended with such a node 2 µm behind a side wall). The shares go
    to the node nearest each triangle's centroid; a node nearest to none (1 of a 10-voxel
    sphere's nodes, 16 of a 48-voxel one's at 1-voxel spacing) takes its nearest triangle
    from a neighbour that keeps another. Only those nodes and their neighbours change
    (``moved``), the shares add up to the surface area to round-off, and at 2-voxel
    spacing they are the centroid rule's exactly."""
    from scipy.spatial import cKDTree

    h = D_GRAIN / voxels
    p = ImageParticle.from_mask(grains.sphere(voxels), h, density=2650.0, node_spacing=spacing * h)
    a = node_areas(p)
    verts, faces = p.surface_mesh("body")
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert a.sum() == pytest.approx(area.sum(), rel=1e-12)
    assert np.all(a > 0.0)
    _, near = cKDTree(p.nodes).query(tri.mean(axis=1))
    centroid_rule = np.bincount(near, weights=area, minlength=p.n_nodes)
    assert np.count_nonzero(centroid_rule == 0.0) == moved // 2
    assert np.count_nonzero(a != centroid_rule) == moved


def test_bad_input_is_refused(sphere):
    model = ContactModel()
    model.add_body(0, sphere)
    model.add_body(1, sphere)
    model.add_wall(2, (0.0, 0.0, 1.0))
    ok = dict(pos=np.array([[0.0, 0.0, 1e-3], [0.0, 0.0, 3e-3]]), quat=np.tile([1.0, 0.0, 0.0, 0.0], (2, 1)),
              vel=np.zeros((2, 3)), angvel=np.zeros((2, 3)))
    wall = (np.zeros((1, 3)), np.zeros((1, 3)))

    def call(ids=model.ids, dt=1e-9, **kw):
        s = dict(ok, **kw)
        return model.compute(ids, s["pos"], s["quat"], s["vel"], s["angvel"], *wall, dt)

    call()
    bad = ok["pos"].copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="body 1"):
        call(pos=bad)
    with pytest.raises(ValueError, match="body 0"):
        call(quat=np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        call(pos=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="unknown body id 7"):
        call(ids=[0, 7])
    with pytest.raises(ValueError, match="dt"):
        call(dt=0.0)
    with pytest.raises(ValueError, match="wall 2"):
        model.compute(model.ids, ok["pos"], ok["quat"], ok["vel"], ok["angvel"], np.full((1, 3), np.inf),
                      np.zeros((1, 3)), 1e-9)
    with pytest.raises(ValueError, match="already"):
        model.add_body(2, sphere)
    with pytest.raises(ValueError, match="normal"):
        model.add_wall(5, (0.0, 0.0, 0.0))
    with pytest.raises(TypeError, match="ImageParticle"):
        model.add_body(6, "grain")
    with pytest.raises(KeyError):
        model.remove_body(9)
    for kw, name in (({"kn": -1.0}, "kn"), ({"ks": -1.0}, "ks"), ({"mu": float("nan")}, "mu"),
                     ({"kn": 0.0}, "kn"), ({"skin": 0.0}, "skin"), ({"mu_wall": -1.0}, "mu_wall"),
                     ({"stiffness": "per_volume"}, "stiffness"), ({"reference_area": 0.0}, "reference_area")):
        with pytest.raises(ValueError, match=name):
            ContactParams(**kw)


def test_grid_aligned_quaternion_places_the_field(sphere):
    """The body frame is the principal frame: quat = axes puts the grid axes on the world axes."""
    q = matrix_to_quat(sphere.axes)
    world = sphere.nodes @ quat_to_matrix(q).T
    np.testing.assert_allclose(world, sphere.body_to_grid(sphere.nodes) - sphere.centroid, atol=1e-15)


def test_fast_path_equals_compute(angular):
    """compute_forces (the hosts' per-step path) gives compute's forces and histories."""
    rng = np.random.default_rng(14)
    pos, quat, vel, angvel, wall_pos, wall_vel = _stack_state(rng, angular)
    a, b = ContactModel(), ContactModel()
    for model in (a, b):
        for k, p in enumerate(angular):
            model.add_body(10 + k, p)
        model.add_wall(20, (0.0, 0.0, 1.0))
        model.add_wall(21, (0.0, 0.0, -1.0))
    for _ in range(4):
        ra = a.compute(a.ids, pos, quat, vel, angvel, wall_pos, wall_vel, 1e-8)
        force, torque, wall_force = b.compute_forces(pos, quat, vel, angvel, wall_pos, wall_vel, 1e-8)
        np.testing.assert_array_equal(force, ra.force)
        np.testing.assert_array_equal(torque, ra.torque)
        np.testing.assert_array_equal(wall_force, ra.wall_force)
    last = b.last_result()
    assert last.n_contact_nodes == ra.n_contact_nodes and last.max_overlap == ra.max_overlap
    np.testing.assert_array_equal(last.force, ra.force)
    with pytest.raises(ValueError, match="pos must be a C-contiguous float64"):
        b.compute_forces(pos[:2], quat, vel, angvel, wall_pos, wall_vel, 1e-8)
    with pytest.raises(ValueError, match="quat"):
        b.compute_forces(pos, quat.astype(np.float32), vel, angvel, wall_pos, wall_vel, 1e-8)


def test_temporal_culling_is_exact_along_a_real_trajectory():
    """Skipping nodes that cannot have reached the other body changes no force: a loaded,
    tumbling three-grain run gives the same forces, step for step, with culling on and off."""
    from idem_yade.experiments.setups import ThreeParticleSetup
    from idem_yade.mechanics.integrator import Engine

    runs = []
    for cull in (True, False):
        scene = ThreeParticleSetup(grain_voxels=20, top_velocity=20.0).build()
        eng = Engine(scene)
        eng.model.temporal_culling = cull
        forces, queries = [], 0
        for _ in range(60):
            eng.step(50)
            forces.append(eng.model.last_result().force.copy())
            queries += eng.model.last_result().n_queries
        runs.append((np.array(forces), queries, eng.model.n_rebuilds))
    (f_on, q_on, _), (f_off, q_off, _) = runs
    assert np.abs(f_off).max() > 0.1  # the grains were loaded
    np.testing.assert_array_equal(f_on, f_off)
    assert q_on < q_off  # and it saved work


# ---------------------------------------------------------------------------------------
# the law does not depend on the node spacing or the image resolution (issue 11)
# ---------------------------------------------------------------------------------------

D_GRAIN = 0.75e-3  # m, the paper's grain
K_AREA = 7e6 / REFERENCE_NODE_AREA  # N/m³: Table 1's K per reference node area


def _sphere_between_plates(voxels, spacing_vox, overlaps, quats, *, per_orientation=False):
    """Mean top-plate force (N) of a 0.75 mm sphere squeezed between two plates, each ``overlap`` deep.

    The overlap is measured from the sphere's own surface (its mean radius: the
    smoothed image's sphere, not the nominal 0.375 mm, which smoothing shrinks by σ²/R);
    the force is averaged over the orientations ``quats`` (the node pattern under the
    plate changes with them). Returns (forces (len(overlaps),), mean radius m); with
    ``per_orientation``, forces (len(quats), len(overlaps)).
    """
    h = D_GRAIN / voxels
    p = ImageParticle.from_mask(grains.sphere(voxels), h, density=2650.0, node_spacing=spacing_vox * h)
    verts, _ = p.surface_mesh("body")
    r = float(np.linalg.norm(verts, axis=1).mean())
    model = ContactModel(ContactParams(mu=0.0))
    model.add_body(0, p)
    model.add_wall(1, (0.0, 0.0, 1.0))
    model.add_wall(2, (0.0, 0.0, -1.0))
    zero = np.zeros((1, 3))
    out = np.zeros((len(quats), len(overlaps)))
    for a, q in enumerate(quats):
        for b, d in enumerate(overlaps):
            walls = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0 * (r - d)]])
            res = model.compute(model.ids, np.array([[0.0, 0.0, r - d]]), q[None], zero, zero, walls,
                                np.zeros((2, 3)), 1e-9)
            out[a, b] = res.wall_force[1, 2]
    return (out if per_orientation else out.mean(axis=0)), r


def test_force_overlap_law_does_not_depend_on_node_spacing_or_resolution():
    """A 0.75 mm sphere squeezed between plates, 10 and 20 µm deep at each plate, mean over 16 orientations.

    The same force within 5 % at node spacings of 1, 2 and 4 voxels (48 voxels across),
    and at 48 and 96 voxels across (2-voxel spacing); within 10 % at 24 voxels. And the
    law is the area law ``F = (K / a_ref) ∫ δ dA = (K / a_ref) π R δ²`` of a sphere on a
    plane, within 5 %. (With Table 1's K per node, ``stiffness="per_node"``, the force at
    1-voxel spacing is 2.5 to 4 times the force at 4 voxels.)
    """
    overlaps = np.array([10e-6, 20e-6])
    quats = random_quat(np.random.default_rng(0), 16)
    ref, r = _sphere_between_plates(48, 2, overlaps, quats)
    np.testing.assert_allclose(ref, K_AREA * math.pi * r * overlaps**2, rtol=0.05)
    for voxels, spacing, tol in ((48, 1, 0.05), (48, 4, 0.05), (96, 2, 0.05), (24, 2, 0.10)):
        f, _ = _sphere_between_plates(voxels, spacing, overlaps, quats)
        np.testing.assert_allclose(f, ref, rtol=tol, err_msg=f"{voxels} voxels, spacing {spacing} voxels")


def _sphere_pair_force(voxels, overlap, quats_a, quats_b):
    """Force (N) per orientation pair of two 0.75 mm spheres pressed ``overlap`` into each other; and R (m)."""
    h = D_GRAIN / voxels
    p = ImageParticle.from_mask(grains.sphere(voxels), h, density=2650.0)
    r = float(np.linalg.norm(p.surface_mesh("body")[0], axis=1).mean())
    model = ContactModel(ContactParams(mu=0.0))
    model.add_body(0, p)
    model.add_body(1, p)
    zero = np.zeros((2, 3))
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0 * r - overlap]])
    return np.array([model.compute(model.ids, pos, np.stack([qa, qb]), zero, zero, None, None, 1e-9).force[1, 2]
                     for qa, qb in zip(quats_a, quats_b)]), r


def test_the_law_at_the_overlaps_where_grains_break():
    """1–3 µm, where a 0.75 mm grain carries its breaking load (issue 27), 16 orientations.

    Sphere between plates, 96 voxels: the mean force follows the area law within 10 % at
    1 µm per plate and within 5 % at 2 and 3 µm (measured 1.08, 1.01, 1.01), and the spread over orientations (sd / mean) is under 12 %
    at 2 and 3 µm (measured: 6 % at 2 µm). At 48 voxels the mean at 2 µm is within 10 %
    (measured 1.05), but one orientation differs from another by 36 % (sd / mean): the
    smoothed voxel surface keeps a staircase of about 1 µm there (issue 27's item 2, not
    yet done). Two spheres 2 µm into each other at 96 voxels: within 10 % of the pair's
    area law ``(K / a_ref) π R Δ² / 2``, and within 5 % at 10 µm at 48 and 96 voxels."""
    quats = random_quat(np.random.default_rng(0), 16)
    quats_b = random_quat(np.random.default_rng(1), 16)
    overlaps = np.array([1e-6, 2e-6, 3e-6])
    f, r = _sphere_between_plates(96, 2, overlaps, quats, per_orientation=True)
    law = K_AREA * math.pi * r * overlaps**2
    assert np.all(np.abs(f.mean(axis=0) / law - 1.0) < [0.10, 0.05, 0.05]), f.mean(axis=0) / law
    spread = f.std(axis=0) / f.mean(axis=0)
    assert np.all(spread[1:] < 0.12), spread
    f48, r48 = _sphere_between_plates(48, 2, overlaps[1:2], quats)
    assert f48[0] == pytest.approx(K_AREA * math.pi * r48 * 4e-12, rel=0.10)
    fp, r = _sphere_pair_force(96, 2e-6, quats, quats_b)
    assert fp.mean() == pytest.approx(K_AREA * math.pi * r * 4e-12 / 2.0, rel=0.10)
    for voxels in (48, 96):
        fp, r = _sphere_pair_force(voxels, 10e-6, quats, quats_b)
        assert fp.mean() == pytest.approx(K_AREA * math.pi * r * 1e-10 / 2.0, rel=0.05), voxels


def test_per_node_law_is_the_papers_and_stiffens_with_the_node_density():
    """stiffness="per_node": every penetrating node has K; 4× the nodes → about 4× the force."""
    h = D_GRAIN / 48
    forces = []
    for s in (1, 4):
        p = ImageParticle.from_mask(grains.sphere(48), h, density=2650.0, node_spacing=s * h)
        model = ContactModel(ContactParams(mu=0.0, stiffness="per_node"))
        model.add_body(0, p)
        model.add_wall(1, (0.0, 0.0, 1.0))
        q = random_quat(np.random.default_rng(3))
        z = (p.nodes @ quat_to_matrix(q).T)[:, 2]
        pos = np.array([[0.0, 0.0, -z.min() - 20e-6]])
        res = model.compute(model.ids, pos, q[None], np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)),
                            np.zeros((1, 3)), 1e-9)
        depth = -(pos[0, 2] + z)
        assert res.force[0, 2] == pytest.approx(7e6 * depth[depth > 0].sum(), rel=1e-12)
        forces.append(res.force[0, 2])
    assert forces[0] > 2.5 * forces[1]


def _pair_law_exact(radius, overlap):
    """Area law of two spheres ``overlap`` into each other, without the small-overlap expansion, N.

    ``(K / a_ref) ∫ δ n_z dA`` over the surface of one inside the other, ``δ`` its depth
    below the other's surface along the other's radius (both directions, half the
    stiffness each, add to one such integral).
    """
    th = np.linspace(0.0, 2.0 * math.sqrt(overlap / radius) + 1e-3, 200001)
    z = 2.0 * radius - overlap - radius * np.cos(th)
    rho = np.hypot(radius * np.sin(th), z)
    depth = np.clip(radius - rho, 0.0, None)
    return K_AREA * np.trapz(depth * (z / rho) * 2.0 * math.pi * radius**2 * np.sin(th), th)


def test_two_spheres_have_the_same_law_whichever_body_s_nodes_penetrate():
    """Two 0.75 mm spheres (48 voxels) pressed together, one sampled every voxel, the other every 4.

    The nodes of each carry half of the pair's force within 5 % (each direction sees the
    whole overlap with half the stiffness), and the pair follows the area law of two
    spheres within 8 %: ``(K / a_ref) ∫ δ n_z dA`` over the lens, which is
    ``(K / a_ref) π R Δ² / 2`` for an overlap Δ to first order in Δ / R (0.98 and 0.96
    of it at 20 and 40 µm). The depth is read from the re-distanced field, whose |∇D| is
    1 near the surface (the smoothed field's is 0.85–0.95, which read the depth about
    10 % short before issue 27; this test then allowed 8 % about 0.9 times the law).
    Both directions at full stiffness (the law before issue 11) would give twice that.
    Means over 12 orientations.
    """
    h = D_GRAIN / 48
    fine = ImageParticle.from_mask(grains.sphere(48), h, density=2650.0, node_spacing=h)
    coarse = ImageParticle.from_mask(grains.sphere(48), h, density=2650.0, node_spacing=4 * h)
    r = float(np.linalg.norm(fine.surface_mesh("body")[0], axis=1).mean())
    model = ContactModel(ContactParams(mu=0.0))
    model.add_body(0, fine)
    model.add_body(1, coarse)
    rng = np.random.default_rng(21)
    u = rng.normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    g_smoothed = float(np.linalg.norm(fine.distance(u * (r - 10e-6))[1], axis=1).mean())
    assert 0.85 < g_smoothed < 0.95  # what the re-distancing corrects
    zero = np.zeros((2, 3))
    for overlap in (20e-6, 40e-6):
        parts = []
        for _ in range(12):
            quat = random_quat(rng, 2)
            pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0 * r - overlap]])
            res = model.compute(model.ids, pos, quat, zero, zero, None, None, 1e-9, want_details=True)
            rec_int, rec_flt = res._records[0], res._records[1]
            of_coarse = rec_flt[rec_int[:, 0] == 1, 2].sum()  # nodes of 1 in 0: force on 1
            of_fine = -rec_flt[rec_int[:, 0] == 0, 2].sum()  # nodes of 0 in 1: minus the force on 0
            parts.append((of_fine, of_coarse, res.force[1, 2]))
        of_fine, of_coarse, total = np.mean(parts, axis=0)
        assert of_fine == pytest.approx(of_coarse, rel=0.05)
        exact = _pair_law_exact(r, overlap)
        assert exact == pytest.approx(K_AREA * math.pi * r * overlap**2 / 2.0, rel=0.05)
        assert total == pytest.approx(exact, rel=0.08)


# ---------------------------------------------------------------------------------------
# the tangential history turns with the contact, and fragments inherit it (issue 11)
# ---------------------------------------------------------------------------------------


def _rigid_turn(pos, quat, axis, angle, centre):
    """Positions and orientations after turning the whole set of bodies by ``angle`` about ``axis`` through ``centre``."""
    q = quat_from_axis_angle(axis, angle)
    r = quat_to_matrix(q)
    return centre + (pos - centre) @ r.T, quat_multiply(np.broadcast_to(q, quat.shape), quat)


@pytest.mark.parametrize("axis", [(0.0, 0.0, 1.0), (0.3, -0.5, 0.8)])
def test_tangential_force_turns_with_a_rigidly_spinning_contact(angular, axis):
    """Two grains pressed together and sheared (static friction), then the pair turned rigidly
    by 0.6 rad in 600 steps about the contact normal (z), or about a tilted axis.

    Nothing moves relative to anything, so each node's tangential force must keep its
    magnitude (to 1e-9: round-off over 600 steps) and turn with the pair: the total tangential force ends rotated
    by the same rotation, within 1e-3 of its magnitude (the tilt and the spin of each step
    compose to the pair's rotation to second order in the step's angle). Projecting the
    history on the new tangent plane only, as before, leaves it behind by the whole turn.
    """
    axis = np.asarray(axis) / np.linalg.norm(axis)
    a, b = angular[0], angular[1]
    model = ContactModel(ContactParams(mu=5.0))  # no slip
    model.add_body(0, a)
    model.add_body(1, b)
    quat = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    z_top = (a.nodes[:, 2]).max()
    z_bot = (b.nodes[:, 2]).min()
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, z_top - z_bot - 0.5 * H]])
    zero = np.zeros((2, 3))
    dt = 1e-8
    shear = np.array([[0.0, 0.0, 0.0], [2.0, 0.8, 0.0]])  # the upper grain slides 0.6 µm: the springs load
    for _ in range(30):
        pos = pos + shear * dt
        res = model.compute(model.ids, pos, quat, shear, zero, None, None, dt, want_details=True)
    before = res.node_forces(1)
    n_before = before.normal
    ft0 = before.force - np.einsum("ij,ij->i", before.force, n_before)[:, None] * n_before
    assert np.linalg.norm(ft0.sum(axis=0)) > 0.05 * np.abs(before.force[:, 2].sum())
    omega = 1000.0  # rad/s: 1e-5 rad per step
    steps = 600
    dt_turn = 0.6 / (omega * steps)
    centre = pos[0] + 0.5 * (pos[1] - pos[0])
    for _ in range(steps):
        pos, quat = _rigid_turn(pos, quat, axis, omega * dt_turn, centre)
        vel = np.cross(omega * axis, pos - centre)
        res = model.compute(model.ids, pos, quat, vel, np.tile(omega * axis, (2, 1)), None, None, dt_turn,
                            want_details=True)
    after = res.node_forces(1)
    assert after.n == before.n
    ft1 = after.force - np.einsum("ij,ij->i", after.force, after.normal)[:, None] * after.normal
    rot = quat_to_matrix(quat_from_axis_angle(axis, 0.6))
    # the same nodes (the records come in the same order): magnitudes kept
    np.testing.assert_allclose(np.linalg.norm(ft1, axis=1), np.linalg.norm(ft0, axis=1), rtol=1e-9)
    total0, total1 = ft0.sum(axis=0), ft1.sum(axis=0)
    np.testing.assert_allclose(total1, rot @ total0, atol=1e-3 * np.linalg.norm(total0))


def test_fragments_inherit_the_parents_histories_by_node(angular):
    """ContactModel.replace_body: the parent's nodes kept by a fragment keep their histories against the wall
    and the neighbour; the neighbour's nodes that touched the parent go to the fragment they lie in."""
    from idem_yade.breakage.fracture import GrainVoxels
    from idem_yade.breakage.fragment import make_fragments

    parent, other = angular[0], angular[1]
    model = ContactModel(ContactParams(mu=5.0))
    model.add_body(0, parent)
    model.add_body(1, other)
    model.add_wall(9, (0.0, 0.0, 1.0))
    quat = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    z_low = parent.nodes[:, 2].min()
    pos = np.array([[0.0, 0.0, -z_low - 0.3 * H], [0.0, 0.0, 0.0]])
    pos[1, 2] = pos[0, 2] + parent.nodes[:, 2].max() - other.nodes[:, 2].min() - 0.6 * H
    vel = np.array([[2.0, 0.0, 0.0], [0.0, 3.0, 0.0]])  # both slide a little: the springs load (μ = 5: no slip)
    zero = np.zeros((2, 3))
    wall = (np.zeros((1, 3)), np.zeros((1, 3)))
    dt = 1e-8
    for _ in range(20):
        pos = pos + vel * dt
        res = model.compute(model.ids, pos, quat, vel, zero, *wall, dt, want_details=True)
    nf = res.node_forces(0)
    assert nf.is_wall.sum() > 3 and (~nf.is_wall).sum() > 3
    # split the parent in two across its long axis, off the contacts (a quarter of its voxels on one side)
    grain = GrainVoxels.from_particle(parent)
    x = grain.points @ parent.axes[:, 0]
    labels = np.zeros(grain.mask.shape, dtype=np.int32)
    labels[tuple(grain.index.T)] = np.where(x < np.quantile(x, 0.25), 1, 2)
    frags = make_fragments(parent, grain, labels, pos=pos[0], rot=np.eye(3), vel=vel[0], angvel=np.zeros(3),
                           strength=1e8, weibull_m=3.0)
    model.replace_body(0, [(5, frags[0].particle), (6, frags[1].particle)])
    fpos = np.array([frags[0].pos, frags[1].pos, pos[1]])
    fquat = np.array([matrix_to_quat(frags[0].rot), matrix_to_quat(frags[1].rot), quat[1]])
    # one step without motion: each inherited spring gives its tangential force back unchanged
    assert sorted(model.ids.tolist()) == [1, 5, 6]
    res2 = model.compute([5, 6, 1], fpos, fquat, np.zeros((3, 3)), np.zeros((3, 3)), *wall, dt, want_details=True)

    def tangential(f):
        return f.force - np.einsum("ij,ij->i", f.force, f.normal)[:, None] * f.normal

    t_before = tangential(nf)
    kept = {"wall": 0, "other": 0}
    for i in (5, 6):
        after = res2.node_forces(i)
        t_after = tangential(after)
        for k in range(after.n):
            hit = np.flatnonzero((np.linalg.norm(nf.point - after.point[k], axis=1) < 1e-12 * H)
                                 & (nf.is_wall == after.is_wall[k]))
            if hit.size:  # a spring of the parent's (its own node, or the other grain's node in it)
                j = hit[0]
                # the same magnitude, turned only as much as the normal turned (a neighbour's node in a
                # fragment sees the fragment's field, whose normal differs a little from the parent's)
                mag = np.linalg.norm(t_before[j])
                assert np.linalg.norm(t_after[k]) == pytest.approx(mag, rel=1e-9)
                turn = math.acos(min(1.0, float(after.normal[k] @ nf.normal[j])))
                assert np.linalg.norm(t_after[k] - t_before[j]) <= 1.01 * mag * turn + 1e-12 * mag
                kept["wall" if after.is_wall[k] else "other"] += 1
    # most springs carry over; the others were parent nodes too close to the fracture to stay on a fragment's surface
    assert kept["wall"] >= 0.5 * nf.is_wall.sum() and kept["other"] >= 0.5 * (~nf.is_wall).sum()
    assert np.linalg.norm(t_before.sum(axis=0)) > 0.1  # there was a shear force, N
    # without the inheritance (remove + add) the tangential forces restart from zero
    fresh = ContactModel(ContactParams(mu=5.0))
    for i, p in ((5, frags[0].particle), (6, frags[1].particle), (1, other)):
        fresh.add_body(i, p)
    fresh.add_wall(9, (0.0, 0.0, 1.0))
    res3 = fresh.compute([5, 6, 1], fpos, fquat, np.zeros((3, 3)), np.zeros((3, 3)), *wall, dt)
    assert np.linalg.norm(res3.wall_force[0, :2]) < 1e-9 * np.linalg.norm(t_before.sum(axis=0))
    with pytest.raises(KeyError):
        model.replace_body(0, [(7, frags[0].particle)])


# ---------------------------------------------------------------------------------------
# energies (for issue 12's energy account)
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cube():
    return ImageParticle.from_mask(np.ones((20, 20, 20), dtype=bool), 1e-3 / 20, density=2650.0)


def test_sliding_block_dissipates_mu_n_v_dt_and_a_static_squeeze_stores_half_k_delta2(cube):
    """A cube on a wall, pressed δ = 2 µm deep: it stores ½ Σ k_p δ_p², the work ∫ F dδ of pressing
    it in (to the trapezoid rule's 0.2 %; its rounded rims make F(δ) not quite linear); the wall then slides
    under it at constant v: once every node slides, each step dissipates μ N v dt exactly,
    and the stored energy is ½ Σ k_p δ_p² + Σ (μ k_p δ_p)² / (2 k_s,p)."""
    q = matrix_to_quat(cube.axes)
    z = (cube.nodes @ quat_to_matrix(q).T)[:, 2]
    delta = 2e-6
    pos = np.array([[0.0, 0.0, -z.min() - delta]])
    mu, v, dt = 0.3, 0.5, 1e-8
    model = ContactModel(ContactParams(mu=mu))
    model.add_body(0, cube)
    model.add_wall(1, (0.0, 0.0, 1.0))
    zero = np.zeros((1, 3))
    res = model.compute(model.ids, pos, q[None], zero, zero, zero, zero, dt)
    n_force = res.force[0, 2]
    depth = -(pos[0, 2] + z)
    face = depth > 0.0
    k = 7e6 * model.node_weights(0)[face]
    d = depth[face]
    assert res.elastic_energy == pytest.approx(0.5 * (k * d**2).sum(), rel=1e-12)
    # and it is the work of pressing it in, ∫ F dδ (½ F δ if the face were flat to its rims)
    steps = np.linspace(0.0, delta, 201)
    f = [model.compute(model.ids, np.array([[0.0, 0.0, -z.min() - s_]]), q[None], zero, zero, zero, zero,
                       dt).force[0, 2] for s_ in steps]
    model.reset_history()
    assert res.elastic_energy == pytest.approx(np.trapz(f, steps), rel=2e-3)
    assert res.friction_dissipation == 0.0
    for _ in range(200):  # 1 µm of sliding: every node reaches its cap (after μ k_n δ / k_s ≤ 0.6 µm)
        res = model.compute(model.ids, pos, q[None], zero, zero, zero, np.array([[v, 0.0, 0.0]]), dt)
    assert res.force[0, 0] == pytest.approx(mu * n_force, rel=1e-9)  # sliding
    assert res.friction_dissipation == pytest.approx(mu * n_force * v * dt, rel=1e-9)
    stored = 0.5 * (k * d**2).sum() + ((mu * k * d) ** 2 / (2 * k)).sum()
    assert res.elastic_energy == pytest.approx(stored, rel=1e-9)


# ---------------------------------------------------------------------------------------
# the grain–grain law is the gradient of its elastic energy (issue 27)
# ---------------------------------------------------------------------------------------


def _collision(parts, speed, seed, dt=1e-9):
    """Two grains meeting head-on along x at ``speed`` (m/s), no friction, no damping, leapfrog at ``dt``.

    Returns (relative change of the kinetic energy, translation + rotation, over the
    collision; the share of the initial kinetic energy that ends as spin).
    """
    from idem_yade.mechanics.integrator import integrate

    rng = np.random.default_rng(seed)
    model = ContactModel(ContactParams(mu=0.0, ks=0.0))
    for k, p in enumerate(parts):
        model.add_body(k, p)
    quat = random_quat(rng, 2)
    zero = np.zeros((2, 3))
    lo, hi = 0.0, parts[0].bounding_radius + parts[1].bounding_radius
    for _ in range(40):  # the distance at which they touch, by bisection
        mid = 0.5 * (lo + hi)
        res = model.compute(model.ids, np.array([[0.0, 0, 0], [mid, 0, 0]]), quat, zero, zero, None, None, dt)
        lo, hi = (mid, hi) if res.n_contact_nodes > 0 else (lo, mid)
    model.reset_history()
    pos = np.array([[0.0, 0, 0], [hi + 0.05e-6, 0, 0]])
    vel = np.array([[speed / 2, 0, 0], [-speed / 2, 0, 0]])
    angvel, angmom = np.zeros((2, 3)), np.zeros((2, 3))
    m = np.array([p.mass for p in parts])
    inertia = np.array([p.inertia for p in parts])
    ke0 = 0.5 * np.sum(m[:, None] * vel**2)
    seen = False
    for _ in range(100000):
        res = model.compute(model.ids, pos, quat, vel, angvel, None, None, dt)
        if res.n_contact_nodes:
            seen = True
        elif seen:
            break
        integrate(pos, quat, vel, angvel, angmom, 1.0 / m, inertia, np.zeros(2, dtype=bool),
                  np.ascontiguousarray(res.force), np.ascontiguousarray(res.torque), np.zeros(3), 0.0, dt)
    assert seen and not res.n_contact_nodes
    ke_rot = 0.5 * np.sum(angmom * angvel)
    return (0.5 * np.sum(m[:, None] * vel**2) + ke_rot) / ke0 - 1.0, ke_rot / ke0


@pytest.fixture(scope="module")
def spheres48():
    return [ImageParticle.from_mask(grains.sphere(48), D_GRAIN / 48, density=2650.0) for _ in range(2)]


@pytest.mark.parametrize("speed", [0.5, 5.0])
def test_a_frictionless_undamped_sphere_collision_keeps_its_kinetic_energy(spheres48, speed):
    """Two 0.75 mm spheres (48 voxels) at 0.5 and 5 m/s (0.3 and 1.3 µm of overlap), 3 orientations:
    translation + rotation keep their kinetic energy within 1e-5 (the law of main ac961fa,
    ``k D n`` with ``½ k D²`` booked, was off by 8e-5 and 8e-4: not the gradient of a potential).
    The staircase of the voxel spheres turns 3–4 % of it into spin (measured, below 6 %)."""
    for seed in range(3):
        dke, spin = _collision(spheres48, speed, seed)
        assert abs(dke) < 1e-5, (seed, dke)
        assert spin < 0.06


@pytest.mark.parametrize("speed, dt, tol", [(0.5, 1e-9, 1e-5), (5.0, 2.5e-10, 2e-5)])
def test_a_frictionless_undamped_angular_collision_keeps_its_kinetic_energy(speed, dt, tol):
    """Two angular 0.75 mm grains (48 voxels), 4 orientations: half or more of the kinetic energy
    goes into spin, and translation + rotation keep it within ``tol``. What is left is the
    integrator's: at 5 m/s it is 5e-5 at 1 ns and 1e-5 at 0.25 ns (measured; the law of
    main ac961fa lost or gained up to 4e-2 at any step)."""
    h = D_GRAIN / 48
    parts = [ImageParticle.from_mask(grains.angular_grain(48, angularity=0.6, elongation=1.3, seed=s), h,
                                     density=2650.0) for s in (1, 2)]
    for seed in range(4):
        dke, spin = _collision(parts, speed, seed, dt)
        assert abs(dke) < tol, (seed, dke)
        assert spin < 1.0
