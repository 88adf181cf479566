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
