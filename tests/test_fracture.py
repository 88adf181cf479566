"""Coupling, loads, Boussinesq field (Eq. 13), cost, Dijkstra path and its refinement, fracture sheet (Eq. 14)."""

import math

import numpy as np
import pytest
from scipy import ndimage
from skimage.graph import MCP_Geometric

from idem_yade.breakage import _fracture_kernel as kern
from idem_yade.breakage import fracture as fr
from idem_yade.particles import grains
from idem_yade.results import fracture_demo

H = 1e-5  # voxel size, m


def _grain(mask, h=H):
    return fr.GrainVoxels.from_mask(np.asarray(mask, dtype=bool), h)


def _couple(grain, points, forces, *, radii=None, uniform=False, **sheet_kw):
    """Loads, cost, path and sheet of one couple (grid-frame points and forces)."""
    loads = fr.Loads.inside(grain, points, forces, radii)
    cost = fr.Cost.uniform(grain) if uniform else fr.Cost.stress(grain, loads)
    path = fr.fracture_path(grain, cost, loads.points[[0, 1]])
    sheet = fr.fracture_sheet(grain, path.points, cost, **sheet_kw)
    return loads, cost, path, sheet


def _sphere_poles(d, h=H):
    """A voxel sphere and its two poles along grid axis 2 (grid frame, m)."""
    g = _grain(grains.sphere(d), h)
    c = g.points.mean(axis=0)
    r = 0.5 * d * h
    return g, c, np.array([c + [0, 0, r], c - [0, 0, r]])


def _path_cost(cost, path):
    c = cost[tuple(path.T)]
    step = np.linalg.norm(np.diff(path, axis=0), axis=1)
    return float(np.sum(0.5 * (c[1:] + c[:-1]) * step))


def _chord_distance(points, a, b):
    e = (b - a) / np.linalg.norm(b - a)
    r = points - a
    return np.linalg.norm(r - np.outer(r @ e, e), axis=1)


def _plane_fit(points):
    m = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - m)
    return m, vt[2]


# --------------------------------------------------------------------------- coupling


def test_couples_pair_the_strongest_with_every_contact_above_the_fraction():
    f = np.array([[0, 0, 1.0], [0, 0, -4.0], [3.0, 0, 0], [0, 0.5, 0], [0, 0, 0]])
    assert fr.couple_contacts(f, fraction=0.5) == ((1, 2),)
    assert fr.couple_contacts(f, fraction=0.2) == ((1, 2), (1, 0))
    assert fr.couple_contacts(f, fraction=0.0) == ((1, 2), (1, 0), (1, 3))  # zero force never couples
    assert fr.couple_contacts(f[:1]) == ()
    assert fr.couple_contacts(np.zeros((3, 3))) == ()
    # equal forces: ties go to the lower index
    assert fr.couple_contacts(np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0]])) == ((0, 1), (0, 2))
    with pytest.raises(ValueError, match="fraction"):
        fr.couple_contacts(f, fraction=1.5)


# --------------------------------------------------------------------------- loads


def test_loads_outside_the_grain_move_inside_along_their_force():
    g = _grain(grains.sphere(20))
    c = g.points.mean(axis=0)
    r = 10 * H
    pts = np.array([c + [0, 0, r + 0.3 * H], c - [0, 0, r - 2 * H], c + [r + 0.5 * H, 0, 0]])
    forces = np.array([[0, 0, -1.0], [0, 0, 1.0], [-1.0, 0, 0]])
    loads = fr.Loads.inside(g, pts, forces, [0.0, 3 * H, 0.5 * H])
    assert np.all(g.contains(loads.points))
    assert not g.contains(pts[[0]])[0] and g.contains(pts[[1]])[0]
    np.testing.assert_array_equal(loads.points[1], pts[1])  # already inside: unchanged
    # the others moved along their force (into the grain), by less than a voxel and a half
    for k in (0, 2):
        shift = loads.points[k] - pts[k]
        d = forces[k] / np.linalg.norm(forces[k])
        np.testing.assert_allclose(shift, (shift @ d) * d, atol=1e-15)
        assert 0.0 < shift @ d <= 1.5 * H
        assert loads.moved[k] == pytest.approx(np.linalg.norm(shift), rel=1e-12)
    # radii: at least a voxel (the floor is reported), given ones kept
    np.testing.assert_allclose(loads.radii, [H, 3 * H, H])
    np.testing.assert_array_equal(loads.floor_bound, [True, False, True])
    np.testing.assert_allclose(fr.Loads.inside(g, pts, forces).radii, H)
    with pytest.raises(ValueError, match="patch radii"):
        fr.Loads.inside(g, pts, forces, [H, -H, H])
    with pytest.raises(ValueError, match="finite"):
        fr.Loads.inside(g, pts, forces * np.nan)


def test_contains_is_the_half_level_of_the_trilinear_mask():
    g = _grain(np.ones((4, 4, 4), dtype=bool))
    # the box's voxel centres sit at index 1..4 of the cropped box (one voxel of margin)
    inside = g.to_grid(np.array([[1.0, 1.0, 1.0], [2.5, 2.5, 2.5], [0.5, 2.0, 2.0], [0.51, 2.0, 2.0], [4.6, 2, 2]]))
    np.testing.assert_array_equal(g.contains(inside), [True, True, True, True, False])


# --------------------------------------------------------------------------- Eq. 13


def test_boussinesq_field_equals_eq13_at_sample_points():
    cp = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 10 * H]])
    cf = np.array([[0.0, 0.0, 2.0], [0.0, 3.0, -4.0]])  # |f| = 2 and 5
    radii = np.array([H, 3 * H])
    x = np.array(
        [
            [0.0, 0.0, 4 * H],  # ahead of load 0 (θ0 = 0), behind-ish of load 1
            [3 * H, 0.0, 4 * H],
            [0.0, 0.0, 0.0],  # on load 0: r clipped, cos θ = 1
            [0.3 * H, 0.0, 0.2 * H],  # within a voxel of load 0
            [0.0, 0.0, -5 * H],  # behind load 0 (cos θ < 0 → 0)
            [0.0, -1.2 * H, 8.4 * H],  # within load 1's patch radius (3 voxels)
        ]
    )

    def eq13(p):
        s = 0.0
        for xc, f, a in zip(cp, cf, radii):
            q = np.linalg.norm(f)
            d = f / q
            r = np.linalg.norm(p - xc)
            cos = 1.0 if r == 0 else float((p - xc) @ d / r)
            s += 3 * q * max(cos, 0.0) / (2 * math.pi * max(r, a) ** 2)
        return s

    want = np.array([eq13(p) for p in x])
    got = fr.boussinesq_field(x, cp, cf, radii=radii)
    np.testing.assert_allclose(got, want, rtol=1e-13)
    # hand values: point 0 is 4 voxels straight ahead of load 0 (cos θ = 1) and
    # 6 voxels from load 1 at cos θ1 = (−6·−4/5) / 6 = 0.8
    hand = 3 * 2 / (2 * math.pi * (4 * H) ** 2) + 3 * 5 * 0.8 / (2 * math.pi * (6 * H) ** 2)
    assert got[0] == pytest.approx(hand, rel=1e-13)
    assert got[4] == pytest.approx(3 * 5 * 0.8 / (2 * math.pi * (15 * H) ** 2), rel=1e-13)  # load 0 behind
    # point 5 is 2 voxels from load 1 (inside its 3-voxel patch): r is clipped to 3 voxels;
    # (x − x1) = (0, −1.2, −1.6) H, d1 = (0, 0.6, −0.8): cos θ1 = (−0.72 + 1.28)/2 = 0.28
    r0 = math.hypot(1.2, 8.4)  # voxels from load 0, at cos θ0 = 8.4 / r0
    hand5 = 3 * 2 * (8.4 / r0) / (2 * math.pi * (r0 * H) ** 2) + 3 * 5 * 0.28 / (2 * math.pi * (3 * H) ** 2)
    assert got[5] == pytest.approx(hand5, rel=1e-12)


def test_boussinesq_numba_kernel_matches_numpy_reference():
    rng = np.random.default_rng(5)
    x = rng.normal(scale=20 * H, size=(500, 3))
    cp = rng.normal(scale=20 * H, size=(4, 3))
    cf = rng.normal(size=(4, 3))
    cf[2] = 0.0  # a zero load contributes nothing
    x[:4] = cp  # points on the loads
    for radii in (H, np.array([H, 2 * H, 0.5 * H, 4 * H])):
        a = fr.boussinesq_field(x, cp, cf, radii=radii)
        b = fr.boussinesq_field_numpy(x, cp, cf, radii=radii)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)
        assert np.all(a >= 0.0)
    with pytest.raises(ValueError, match="radii"):
        fr.boussinesq_field(x, cp, cf, radii=0.0)
    with pytest.raises(ValueError, match="one per load"):
        fr.boussinesq_field(x, cp, cf, radii=[H, H])


# --------------------------------------------------------------------------- cost


def test_cost_is_the_log_of_stress_between_percentiles():
    # percentiles (0, 100): S_lo, S_hi are the extremes, and C is linear in log S
    s = np.array([1.0, 10.0, 100.0, 1000.0])
    c = fr.stress_cost(s, epsilon=0.01, percentiles=(0.0, 100.0))
    np.testing.assert_allclose(c, [1.01, 0.01 + 2 / 3, 0.01 + 1 / 3, 0.01], rtol=1e-12)
    # default percentiles: the 1 % least stressed cost 1 + ε, the 1 % most stressed ε
    rng = np.random.default_rng(3)
    s = np.exp(rng.normal(scale=2.0, size=10_000))  # P99/P1 ≈ 1e4: the floor does not bind
    c = fr.stress_cost(s, epsilon=1e-3)
    lo, hi = np.percentile(s, [1, 99])
    np.testing.assert_allclose(c, 1e-3 + (np.log(hi) - np.log(np.clip(s, lo, hi))) / np.log(hi / lo), rtol=1e-12)
    assert np.mean(c == 1.0 + 1e-3) == pytest.approx(0.01, abs=1e-3)
    assert np.mean(c == 1e-3) == pytest.approx(0.01, abs=1e-3)
    order = np.argsort(s)
    assert np.all(np.diff(c[order]) <= 0.0)  # monotone: more stress, less cost
    # no stress behind every load: S_lo floors at S_FLOOR · S_hi, C stays finite
    z = np.r_[np.zeros(50), np.geomspace(1.0, 1e3, 50)]
    cz = fr.stress_cost(z)
    assert np.all(np.isfinite(cz)) and np.all(cz[:50] == 1.0 + 1e-3)
    np.testing.assert_allclose(fr.stress_cost(np.full(5, 2.0), epsilon=0.01), 1.01)
    with pytest.raises(ValueError, match="epsilon"):
        fr.stress_cost(s, epsilon=0.0)
    with pytest.raises(ValueError, match="percentiles"):
        fr.stress_cost(s, percentiles=(50.0, 10.0))
    with pytest.raises(ValueError, match=">= 0"):
        fr.stress_cost(-s)


def _two_opposite_loads(size):
    """The demo grain with two opposite 80 N loads at its top and bottom (grid frame, m)."""
    p = fracture_demo.demo_particle(size)
    pts = np.array([fracture_demo._surface_point(p, (0.15, 0.1, 1.0)),
                    fracture_demo._surface_point(p, (-0.15, -0.1, -1.0))]) + p.centroid
    e = (pts[1] - pts[0]) / np.linalg.norm(pts[1] - pts[0])
    return p, pts, np.array([80.0 * e, -80.0 * e])


def test_log_cost_has_contrast_across_the_grain_where_the_linear_one_is_flat():
    p, pts, forces = _two_opposite_loads(32)
    g = fr.GrainVoxels.from_particle(p)
    loads = fr.Loads.inside(g, pts, forces, 30e-6)
    s = fr.boussinesq_field(g.points, loads.points, loads.forces, radii=loads.radii)
    c = fr.stress_cost(s)
    # the symptom of the linear inversion (S_max − S)/(S_max − S_min): S falls as 1/r²,
    # so nearly every voxel costs nearly the most
    linear = (s.max() - s) / (s.max() - s.min())
    assert np.mean(linear > 0.9) > 0.99
    # on the log scale most voxels are far from both extremes
    assert np.mean(c > 0.9) < 0.10
    assert np.mean((c > 0.1) & (c < 0.9)) > 0.75


def test_cost_is_the_same_function_of_position_at_any_resolution():
    # a 0.6 mm sphere at 32 and 64 voxels, the same physical loads and patch radius
    d_phys = 0.6e-3
    costs, grains_, s_max = {}, {}, {}
    rng = np.random.default_rng(8)
    probe = rng.uniform(-0.35, 0.35, size=(400, 3)) * d_phys  # about the centre, inside the sphere
    probe = probe[np.linalg.norm(probe, axis=1) < 0.45 * d_phys]
    for n in (32, 64):
        h = d_phys / n
        g, c, poles = _sphere_poles(n, h)
        lateral = c + [0.0, 0.5 * d_phys, 0.0]
        loads = fr.Loads.inside(g, np.r_[poles, lateral[None]], [[0, 0, -1.0], [0, 0, 1.0], [0, -0.6, 0.2]],
                                25e-6)
        costs[n] = fr.Cost.stress(g, loads)
        grains_[n] = (g, c)
        # S at the top load: with the patch radius it does not grow with the resolution;
        # a one-voxel clip makes it grow as 1/h²
        s_max[n] = (fr.boussinesq_field(loads.points[:1], loads.points, loads.forces, radii=loads.radii)[0],
                    fr.boussinesq_field(loads.points[:1], loads.points, loads.forces, radii=h)[0])
    assert s_max[64][0] == pytest.approx(s_max[32][0], rel=0.02)
    assert s_max[64][1] / s_max[32][1] == pytest.approx(4.0, rel=0.05)
    lo32, hi32 = costs[32].s_range
    lo64, hi64 = costs[64].s_range
    assert hi64 == pytest.approx(hi32, rel=0.03) and lo64 == pytest.approx(lo32, rel=0.05)
    at = {n: costs[n].at(grains_[n][0], probe + grains_[n][1]) for n in (32, 64)}
    assert np.abs(at[64] - at[32]).max() < 0.02


def test_cost_between_voxels_matches_reference_voxels_and_gradient():
    g = _grain(grains.angular_grain(22, angularity=0.7, seed=6))
    rng = np.random.default_rng(4)
    idx = g.index.astype(np.float64)
    pts = g.to_grid(g.index[[np.argmax(idx @ [0.2, 0.3, 1.0]), np.argmax(idx @ [0.1, -0.4, -1.0]),
                             np.argmax(idx @ [1.0, 0.0, 0.0])]])
    loads = fr.Loads.inside(g, pts, [[0.5, 0.2, -1.0], [-0.3, 0.4, 1.0], [-1.0, 0.1, 0.0]], [2 * H, H, 1.5 * H])
    voxel = fr.Cost.from_voxels(g, 0.5 + rng.random(g.n_voxels))
    for cost in (fr.Cost.stress(g, loads), voxel):
        q = g.points[rng.choice(g.n_voxels, 300)] + rng.uniform(-0.7, 0.7, size=(300, 3)) * H
        c, grad = cost.at(g, q, gradient=True)
        c_ref, grad_ref = cost.at(g, q, gradient=True, _reference=True)
        np.testing.assert_allclose(c, c_ref, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(grad, grad_ref, rtol=1e-9, atol=1e-12)
        # at the voxel centres, the cost is the voxel cost (Dijkstra's)
        np.testing.assert_allclose(cost.at(g, g.points), cost.voxels, rtol=1e-11)
    # the stress cost's gradient is its derivative (central differences, per voxel)
    stress = fr.Cost.stress(g, loads)
    q = g.points[rng.choice(g.n_voxels, 200)] + rng.uniform(-0.3, 0.3, size=(200, 3)) * H
    c, grad = stress.at(g, q, gradient=True)
    dq = 1e-6
    fd = np.stack([(stress.at(g, q + dq * H * e) - stress.at(g, q - dq * H * e)) / (2 * dq) for e in np.eye(3)],
                  axis=1)
    inner = (c > stress.epsilon + 1e-9) & (c < 1.0 + stress.epsilon - 1e-9)  # away from the clipped ends
    assert inner.sum() > 150
    np.testing.assert_allclose(grad[inner], fd[inner], rtol=1e-4, atol=1e-6)
    # outside the grain the stress cost is the highest, flat
    far = g.to_grid(np.array([[0.0, 0.0, 0.0]]))
    assert stress.at(g, far)[0] == 1.0 + stress.epsilon


# --------------------------------------------------------------------------- Dijkstra


def test_dijkstra_matches_mcp_geometric_on_random_costs():
    rng = np.random.default_rng(1)
    mask = grains.ellipsoid((11.0, 8.0, 6.0), rotation=None)
    for trial in range(3):
        cost = np.where(mask, 0.1 + rng.random(mask.shape), np.inf)
        vox = np.argwhere(mask)
        a, b = vox[rng.choice(len(vox), 2, replace=False)]
        path, total = fr.shortest_path(cost, a, b)
        mcp = MCP_Geometric(cost, fully_connected=True)
        cum, _ = mcp.find_costs([tuple(a)], [tuple(b)], find_all_ends=False)
        assert total == pytest.approx(cum[tuple(b)], rel=1e-12)
        assert total == pytest.approx(_path_cost(cost, path), rel=1e-12)
        np.testing.assert_array_equal(path[0], a)
        np.testing.assert_array_equal(path[-1], b)
        assert np.abs(np.diff(path, axis=0)).max() == 1  # 26-connected steps
        assert np.all(mask[tuple(path.T)])


def test_dijkstra_unreachable_and_bad_input():
    cost = np.ones((5, 5, 5))
    cost[2] = np.inf  # a wall
    path, total = fr.shortest_path(cost, (0, 0, 0), (4, 4, 4))
    assert path.shape == (0, 3) and total == math.inf
    path, total = fr.shortest_path(cost, (1, 1, 1), (1, 1, 1))
    assert path.shape == (1, 3) and total == 0.0
    with pytest.raises(ValueError, match="outside the cost array"):
        fr.shortest_path(cost, (0, 0, 5), (1, 1, 1))
    with pytest.raises(ValueError, match="non-traversable"):
        fr.shortest_path(cost, (2, 0, 0), (1, 1, 1))
    with pytest.raises(ValueError, match="3-D"):
        fr.shortest_path(np.ones((3, 3)), (0, 0), (1, 1))
    with pytest.raises(ValueError, match="> 0"):
        fr.shortest_path(np.zeros((3, 3, 3)), (0, 0, 0), (1, 1, 1))


def test_snap_to_grain_finds_the_nearest_voxel():
    rng = np.random.default_rng(2)
    g = _grain(grains.angular_grain(24, seed=4))
    pts = g.points[rng.choice(g.n_voxels, 10)] + rng.normal(scale=3 * H, size=(10, 3))
    pts[0] = g.origin - 30 * H  # far outside
    got = fr.snap_to_grain(g, pts)
    f = g.to_index(pts)
    for x, idx in zip(f, got):
        d2 = np.sum((g.index - x) ** 2, axis=1)
        assert np.sum((idx - x) ** 2) == pytest.approx(d2.min(), abs=1e-9)
        assert g.mask[tuple(idx)]


@pytest.mark.parametrize("d", [41, 44])
def test_dijkstra_path_between_poles_lies_on_the_axis(d):
    g, c, poles = _sphere_poles(d)
    loads, cost, path, _ = _couple(g, poles, [[0, 0, -1.0], [0, 0, 1.0]])
    for pts in (g.to_grid(path.voxels - g.lo), path.points):  # the voxel path and the refined one
        off_axis = np.linalg.norm((pts - c)[:, :2], axis=1) / H
        assert off_axis.max() <= 1.0
    assert path.voxels.shape[0] >= d - 1
    np.testing.assert_allclose(path.points[[0, -1]], loads.points)  # from load to load
    assert path.energy <= path.cost * (1 + 1e-9)


# --------------------------------------------------------------------------- refined path


def test_refined_path_on_a_uniform_cost_is_the_straight_chord():
    # on a flat cost the lattice's shortest paths tie; the one Dijkstra finds zigzags by
    # voxels, while the refined path is the chord (the grain is convex)
    g = _grain(grains.ellipsoid((18.0, 11.0, 8.0), rotation=None))
    idx = g.index.astype(np.float64)
    a = g.to_grid(g.index[np.argmax(idx @ [1.0, 0.45, 0.3])])
    b = g.to_grid(g.index[np.argmax(idx @ [-1.0, -0.2, -0.35])])
    cost = fr.Cost.uniform(g)
    path = fr.fracture_path(g, cost, [a, b])
    lattice = g.to_grid(path.voxels - g.lo)
    assert _chord_distance(lattice, a, b).max() > 1.5 * H
    assert _chord_distance(path.points, a, b).max() < 0.05 * H
    assert path.energy == pytest.approx((1 + 1e-3) * np.linalg.norm(b - a) / H, rel=1e-3)
    assert path.energy < path.cost


def test_refined_path_bends_around_a_notch_and_stays_inside():
    # a U: the chord between the tips of its legs crosses the gap; the path goes round
    u = np.zeros((36, 10, 30), dtype=bool)
    u[:, :, :8] = True
    u[:8, :, :] = True
    u[-8:, :, :] = True
    g = _grain(u)
    a, b = g.to_grid(np.array([[4.5, 5.0, 29.0], [32.5, 5.0, 29.0]]))
    for cost in (fr.Cost.uniform(g), fr.Cost.stress(g, fr.Loads.inside(g, [a, b], [[1.0, 0, 0], [-1.0, 0, 0]]))):
        path = fr.fracture_path(g, cost, [a, b])
        assert np.all(g.contains(path.points))
        assert path.energy <= path.cost + 1e-9
        assert path.points[:, 2].min() < g.origin[2] + 10 * H  # it went down to the U's base
    # the uniform one hugs the inner corners: each tip (4 voxels from the leg's inner face
    # at box index 8.5, 20.5 above the base's top at 8.5) to its corner, and across the
    # 20-voxel gap; shorter than the voxel path
    path = fr.fracture_path(g, fr.Cost.uniform(g), [a, b])
    length = np.sum(np.linalg.norm(np.diff(path.points, axis=0), axis=1)) / H
    assert length == pytest.approx(2 * math.hypot(4.0, 20.5) + 20.0, abs=1.0)
    assert length < np.sum(np.linalg.norm(np.diff(path.voxels, axis=0), axis=1))


def test_refine_kernel_matches_numpy_reference():
    g = _grain(grains.angular_grain(22, angularity=0.8, seed=9))
    idx = g.index.astype(np.float64)
    pts = g.to_grid(g.index[[np.argmax(idx @ [0.2, 0.3, 1.0]), np.argmax(idx @ [0.1, -0.4, -1.0])]])
    loads = fr.Loads.inside(g, pts, [[0.5, 0.2, -1.0], [-0.3, 0.4, 1.0]], 2 * H)
    for cost in (fr.Cost.stress(g, loads), fr.Cost.uniform(g)):
        a, b = fr.snap_to_grain(g, loads.points)
        vox, _ = fr.shortest_path(cost.box, a, b)
        x0 = kern.resample_numpy(np.r_[g.to_index(loads.points[:1]), vox, g.to_index(loads.points[1:])], 24)
        fast = kern.refine_kernel(cost._model, np.ascontiguousarray(x0), 60, 1e-3)
        ref = kern.refine_numpy(cost._model, x0, 60, 1e-3)
        assert fast[2] == ref[2]  # the same number of steps
        np.testing.assert_allclose(fast[0], ref[0], rtol=0, atol=1e-9)
        assert fast[1] == pytest.approx(ref[1], rel=1e-12)
        assert fast[1] <= kern.polyline_energy(cost._model, np.ascontiguousarray(x0))
        # and the whole refinement through both
        got = fr.refine_path(g, cost, vox, ends=loads.points, max_steps=60)
        want = fr.refine_path(g, cost, vox, ends=loads.points, max_steps=60, _reference=True)
        np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-9 * H)
    np.testing.assert_allclose(kern.resample_kernel(np.ascontiguousarray(x0), 17), kern.resample_numpy(x0, 17),
                               atol=1e-12)


# --------------------------------------------------------------------------- sheet


@pytest.mark.parametrize("d", [41, 44])
def test_sheet_of_sphere_loaded_at_poles_is_a_plane_through_both_poles(d):
    g, c, poles = _sphere_poles(d)
    _, _, _, sheet = _couple(g, poles, [[0, 0, -1.0], [0, 0, 1.0]], smoothing=H)
    x = sheet.surface()[sheet.inside]
    m, n = _plane_fit(x)
    assert np.abs((x - m) @ n).max() <= H  # a plane within a voxel
    assert np.abs((poles - m) @ n).max() <= H  # through both poles
    assert abs(n[2]) < 1e-3  # containing the load axis
    side = sheet.side(g.points)
    assert abs(side.mean() - 0.5) < 0.01


def test_sheet_passes_through_the_spine_and_reaches_the_boundary_on_both_sides():
    mask = grains.angular_grain(30, angularity=0.7, elongation=1.3, seed=5)
    g = _grain(mask)
    idx = g.index.astype(np.float64)
    top = g.to_grid(g.index[np.argmax(idx @ [0.3, 0.1, 1.0])])
    bot = g.to_grid(g.index[np.argmax(idx @ [-0.5, 0.2, -1.0])])
    pts = np.array([top, bot])
    forces = np.array([[0.4, -0.2, -1.0], [-0.4, 0.2, 1.0]])
    _, _, path, sheet = _couple(g, pts, forces, smoothing=H)
    loc = sheet.local(sheet.spine)
    miss = np.abs(loc[:, 2] - sheet.height_at(loc[:, 0], loc[:, 1]))
    assert miss.max() <= H  # through the spine within a voxel
    # the sheet's inside part reaches the grain's surface on both sides of the spine
    surface = g.mask & ~ndimage.binary_erosion(g.mask)
    surf_pts = g.to_grid(np.argwhere(surface))
    sl = sheet.local(surf_pts)
    near = np.abs(sl[:, 2] - sheet.height_at(sl[:, 0], sl[:, 1])) <= H
    v_spine = np.interp(sl[near, 0], loc[:, 0], loc[:, 1])
    assert np.any(sl[near, 1] < v_spine - 5 * H) and np.any(sl[near, 1] > v_spine + 5 * H)
    side = sheet.side(g.points)
    np.testing.assert_array_equal(side, sheet.side_numpy(g.points))  # numba kernel vs reference
    assert 0.1 < side.mean() < 0.9  # both sides have a good share of the grain
    # non-planar: the inside part departs from its best plane by more than a voxel
    x = sheet.surface()[sheet.inside]
    m, n = _plane_fit(x)
    assert np.abs((x - m) @ n).max() > H
    assert sheet.plane_deviation() == pytest.approx(np.sqrt(np.mean(((x - m) @ n) ** 2)), rel=1e-9)


def test_sheet_follows_a_band_of_low_cost_by_the_recursion():
    # a box, a straight spine along axis 0 at the mid-height, and a low-cost band along
    # the tilted plane w = 0.4 v through the spine: the sheet must follow the band
    mask = np.zeros((24, 40, 40), dtype=bool)
    mask[2:22, 2:38, 2:38] = True
    g = _grain(mask)
    spine = g.to_grid(np.array([[i, 21, 21] for i in range(3, 23)], dtype=np.float64))
    rel = g.index - [0, 21, 21]
    band = np.exp(-((rel[:, 2] - 0.4 * rel[:, 1]) ** 2) / 2.0)
    cost = fr.Cost.from_voxels(g, fr.stress_cost(band))
    # one angle, (k + ½)π/1 = π/2: e3 = e1 × p = axis 0 × axis 1 = axis 2
    sheet = fr.fracture_sheet(g, spine, cost, n_angles=1)
    np.testing.assert_allclose(sheet.frame[:, 2], [0, 0, 1], atol=1e-12)
    uu, vv = np.meshgrid(sheet.u, sheet.v, indexing="ij")
    want = 0.4 * vv  # local v is along grid axis 1 (e2 = e3 × e1)
    err = np.abs(sheet.height - want)[sheet.inside] / H
    assert err.max() <= 1.0


def test_equal_costs_give_the_flattest_sheet_even_near_outside_cells():
    # an L-shaped grain with a uniform cost: no cost difference anywhere inside, so the
    # penalty makes the sheet a plane, and the grain's outline must not bend it
    mask = np.zeros((20, 30, 30), dtype=bool)
    mask[1:19, 1:29, 1:12] = True
    mask[1:19, 1:12, 1:29] = True
    g = _grain(mask)
    spine = g.to_grid(np.array([[i, 6, 6] for i in range(2, 19)], dtype=np.float64))
    cost = fr.Cost.uniform(g)
    for n_angles in (1, 12):
        sheet = fr.fracture_sheet(g, spine, cost, n_angles=n_angles, smoothing=2 * H)
        spine_w = sheet.local(sheet.spine)[0, 2]
        np.testing.assert_allclose(sheet.height, spine_w, atol=1e-9)


def test_plane_is_the_one_of_lowest_mean_cost_refined_and_deterministic():
    mask = grains.ellipsoid((16.0, 10.0, 6.0))
    g = _grain(mask)
    c = g.points.mean(axis=0)
    pts = np.array([c + [0, 0, 6.5 * H], c - [0, 0, 6.5 * H]])
    forces = [[0, 0, -1.0], [0, 0, 1.0]]
    loads, cost, path, sheet = _couple(g, pts, forces, n_angles=8)
    # brute force over the same angles: tent-weighted mean cost over each section
    e1 = sheet.frame[:, 0]
    a = g.to_index(sheet.origin[None, :])[0]
    rel = g.index - a
    p, q = fr._perpendicular_basis(e1)
    means, areas = [], []
    for k in range(8):
        phi = math.pi * (k + 0.5) / 8
        e3 = math.cos(phi) * p + math.sin(phi) * q
        t = np.maximum(1.0 - np.abs(rel @ e3), 0.0)
        means.append(np.sum(t * cost.voxels) / t.sum())
        areas.append(t.sum())
    angles, mean, area = fr.plane_costs(g, cost, a, e1, 8)
    np.testing.assert_allclose(mean, means, rtol=1e-12)
    np.testing.assert_allclose(area, areas, rtol=1e-12)
    ref = fr.plane_costs(g, cost, a, e1, 8, _reference=True)
    np.testing.assert_allclose(ref[1], mean, rtol=1e-12)
    assert sheet.mean_cost == pytest.approx(min(means), rel=1e-12)
    # loaded across its thinnest axis, the grain is cut across its longest one (the
    # smaller section lies nearer the loads, so its mean cost is lower)
    assert abs(sheet.frame[0, 2]) > 0.9
    # the two sampled angles next to that plane tie (the ellipsoid is symmetric about
    # it, and it is a lattice plane): the lower one is kept, not refined
    k = int(np.argmin(means))
    assert means[(k - 1) % 8] == pytest.approx(means[k], rel=1e-9) or means[(k + 1) % 8] == pytest.approx(
        means[k], rel=1e-9)
    assert sheet.angle == angles[0]
    again = _couple(g, pts, forces, n_angles=8)[-1]
    np.testing.assert_array_equal(again.height, sheet.height)
    assert again.angle == sheet.angle


def test_best_angle_is_the_vertex_of_a_sampled_parabola():
    n = 12
    angles = np.pi * (np.arange(n) + 0.5) / n
    for target in (0.61, 1.0, 2.9, 0.02):
        # a mean cost that is a parabola of the angle near its minimum (periodic in π)
        dphi = (angles - target + 0.5 * np.pi) % np.pi - 0.5 * np.pi
        mean = 0.3 + dphi**2
        phi, k = fr.best_angle(angles, mean, np.ones(n))
        assert k == int(np.argmin(mean))
        assert (phi - target + 0.5 * np.pi) % np.pi - 0.5 * np.pi == pytest.approx(0.0, abs=1e-12)


def test_tied_planes_go_to_the_smaller_section_then_the_lower_angle():
    # a uniform cost ties every angle: the smallest section wins, and it is not refined
    g = _grain(grains.ellipsoid((16.0, 10.0, 6.0)))
    c = g.points.mean(axis=0)
    spine = np.array([c + [0, 0, 5.5 * H], c - [0, 0, 5.5 * H]])
    cost = fr.Cost.uniform(g)
    sheet = fr.fracture_sheet(g, spine, cost, n_angles=8)
    angles, mean, area = fr.plane_costs(g, cost, g.to_index(spine[:1])[0], sheet.frame[:, 0], 8)
    assert np.ptp(mean) < 1e-12
    smallest = np.flatnonzero(area <= area.min() * (1 + 1e-9))
    assert smallest.size == 2  # the ellipsoid's two sections next to its y–z plane
    assert sheet.angle == angles[smallest[0]]
    assert fr.best_angle(angles, np.ones(8), np.ones(8)) == (angles[0], 0)
    assert fr.best_angle(angles, np.ones(8), np.r_[2.0, 2.0, 1.0, 3.0, 1.0, 2, 2, 2]) == (angles[2], 2)


def test_sheet_kernel_and_samplers_match_numpy_references():
    mask = grains.angular_grain(22, angularity=0.8, seed=9)
    g = _grain(mask)
    idx = g.index.astype(np.float64)
    pts = g.to_grid(g.index[[np.argmax(idx @ [0.2, 0.3, 1.0]), np.argmax(idx @ [0.1, -0.4, -1.0])]])
    forces = np.array([[0.5, 0.2, -1.0], [-0.3, 0.4, 1.0]])
    loads, cost, path, sheet = _couple(g, pts, forces)
    assert np.ptp(sheet.height) > H  # a case where the recursion does bend the sheet
    # on voxel costs (the same numbers in both) the heights are the same
    for values in (1.0 + np.arange(g.n_voxels) % 7, np.round(cost.voxels, 2) + 0.01):
        voxel_cost = fr.Cost.from_voxels(g, values)
        a = fr.fracture_sheet(g, path.points, voxel_cost)
        b = fr.fracture_sheet(g, path.points, voxel_cost, _reference=True)
        np.testing.assert_allclose(a.height, b.height, rtol=0, atol=1e-12 * H)
    ref = fr.fracture_sheet(g, path.points, cost, _reference=True)
    np.testing.assert_allclose(sheet.height, ref.height, rtol=0, atol=1e-12 * H)
    # the voxel sampler: inside points are trilinear, outside corners take inside means
    cost_box = np.where(g.mask, 1.0 + np.arange(g.mask.size).reshape(g.mask.shape) % 7, np.inf)
    q = np.random.default_rng(0).uniform(-1, np.array(g.mask.shape), size=(300, 3))
    want, want_g = kern.sample_grad_numpy(cost_box, 9.0, q)
    got = np.array([kern.sample_grad(cost_box, 9.0, *x) for x in q])
    np.testing.assert_allclose(got[:, 0], want, rtol=1e-12)
    np.testing.assert_allclose(got[:, 1:], want_g, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose([kern.sample(cost_box, 9.0, *x) for x in q], want, rtol=1e-12)
    np.testing.assert_allclose([kern.mask_value(g.mask.astype(float), *x) for x in q],
                               kern.mask_value_numpy(g.mask.astype(float), q), rtol=1e-12)


def test_sheet_input_errors():
    g = _grain(grains.sphere(10))
    cost = fr.Cost.uniform(g)
    with pytest.raises(ValueError, match="spine"):
        fr.fracture_sheet(g, np.zeros((1, 3)), cost)
    with pytest.raises(ValueError, match="n_angles"):
        fr.fracture_sheet(g, g.points[:2], cost, n_angles=0)
    with pytest.raises(ValueError, match="smoothing"):
        fr.fracture_sheet(g, g.points[:2], cost, smoothing=-H)
    with pytest.raises(TypeError, match="Cost"):
        fr.fracture_sheet(g, g.points[:2], cost.box)
    with pytest.raises(ValueError, match="one value per grain voxel"):
        fr.Cost.from_voxels(g, np.ones(3))
    with pytest.raises(ValueError, match="> 0"):
        fr.Cost.from_voxels(g, np.zeros(g.n_voxels))


def test_demo_writes_a_picture(tmp_path):
    out = tmp_path / "demo.png"
    assert fracture_demo.main(["--demo", str(out), "--size", "24"]) == 0
    assert out.stat().st_size > 10_000
