"""Coupling, Boussinesq field (Eq. 13), cost, Dijkstra path and fracture sheet (Eq. 14)."""

import math

import numpy as np
import pytest
from scipy import ndimage
from skimage.graph import MCP_Geometric

from idem_yade.breakage import fracture as fr
from idem_yade.results import fracture_demo
from idem_yade.particles import grains

H = 1e-5  # voxel size, m


def _grain(mask):
    return fr.GrainVoxels.from_mask(np.asarray(mask, dtype=bool), H)


def _couple(grain, points, forces, **sheet_kw):
    """Field, cost box, path and sheet of one couple (grid-frame points and forces)."""
    points = np.asarray(points, dtype=np.float64)
    forces = np.asarray(forces, dtype=np.float64)
    s = fr.boussinesq_field(grain.points, points, forces, min_distance=H)
    cost = np.full(grain.mask.shape, np.inf)
    cost[grain.mask] = fr.stress_cost(s)
    a, b = fr.snap_to_grain(grain, points)
    path, total = fr.shortest_path(cost, a, b)
    sheet = fr.fracture_sheet(grain, path, s, cost, ends=points, **sheet_kw)
    return s, cost, path, total, sheet


def _sphere_poles(d):
    """A voxel sphere and its two poles along grid axis 2 (grid frame, m)."""
    mask = grains.sphere(d)
    g = _grain(mask)
    c = g.points.mean(axis=0)
    r = 0.5 * d * H
    poles = np.array([c + [0, 0, r], c - [0, 0, r]])
    return g, c, poles


def _path_cost(cost, path):
    c = cost[tuple(path.T)]
    step = np.linalg.norm(np.diff(path, axis=0), axis=1)
    return float(np.sum(0.5 * (c[1:] + c[:-1]) * step))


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


# --------------------------------------------------------------------------- Eq. 13


def test_boussinesq_field_equals_eq13_at_sample_points():
    cp = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 10 * H]])
    cf = np.array([[0.0, 0.0, 2.0], [0.0, 3.0, -4.0]])  # |f| = 2 and 5
    x = np.array(
        [
            [0.0, 0.0, 4 * H],  # ahead of load 0 (θ0 = 0), behind-ish of load 1
            [3 * H, 0.0, 4 * H],
            [0.0, 0.0, 0.0],  # on load 0: r clipped, cos θ = 1
            [0.3 * H, 0.0, 0.2 * H],  # within a voxel of load 0
            [0.0, 0.0, -5 * H],  # behind load 0 (cos θ < 0 → 0)
        ]
    )

    def eq13(p):
        s = 0.0
        for xc, f in zip(cp, cf):
            q = np.linalg.norm(f)
            d = f / q
            r = np.linalg.norm(p - xc)
            cos = 1.0 if r == 0 else float((p - xc) @ d / r)
            s += 3 * q * max(cos, 0.0) / (2 * math.pi * max(r, H) ** 2)
        return s

    want = np.array([eq13(p) for p in x])
    got = fr.boussinesq_field(x, cp, cf, min_distance=H)
    np.testing.assert_allclose(got, want, rtol=1e-13)
    # hand values: point 0 is 4 voxels straight ahead of load 0 (cos θ = 1) and
    # 6 voxels from load 1 at cos θ1 = (−6·−4/5) / 6 = 0.8
    hand = 3 * 2 / (2 * math.pi * (4 * H) ** 2) + 3 * 5 * 0.8 / (2 * math.pi * (6 * H) ** 2)
    assert got[0] == pytest.approx(hand, rel=1e-13)
    assert got[4] == pytest.approx(3 * 5 * 0.8 / (2 * math.pi * (15 * H) ** 2), rel=1e-13)  # load 0 behind
    # on load 0: r clipped to a voxel, cos θ0 = 1; load 1 is 10 voxels away at
    # (x − x1) = (0, 0, −10 H), d1 = (0, 0.6, −0.8): cos θ1 = 0.8
    on_load = 3 * 2 / (2 * math.pi * H**2) + 3 * 5 * 0.8 / (2 * math.pi * (10 * H) ** 2)
    assert got[2] == pytest.approx(on_load, rel=1e-13)


def test_boussinesq_numba_kernel_matches_numpy_reference():
    rng = np.random.default_rng(5)
    x = rng.normal(scale=20 * H, size=(500, 3))
    cp = rng.normal(scale=20 * H, size=(4, 3))
    cf = rng.normal(size=(4, 3))
    cf[2] = 0.0  # a zero load contributes nothing
    x[:4] = cp  # points on the loads
    a = fr.boussinesq_field(x, cp, cf, min_distance=H)
    b = fr.boussinesq_field_numpy(x, cp, cf, min_distance=H)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)
    assert np.all(a >= 0.0)
    with pytest.raises(ValueError, match="min_distance"):
        fr.boussinesq_field(x, cp, cf, min_distance=0.0)


def test_cost_is_inverted_normalised_stress():
    s = np.array([0.0, 1.0, 3.0, 4.0])
    c = fr.stress_cost(s, epsilon=0.01)
    np.testing.assert_allclose(c, [1.01, 0.76, 0.26, 0.01], rtol=1e-12)
    np.testing.assert_allclose(fr.stress_cost(np.full(5, 2.0), epsilon=0.01), 1.01)
    with pytest.raises(ValueError, match="epsilon"):
        fr.stress_cost(s, epsilon=0.0)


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


@pytest.mark.parametrize("d", [41, 44])
def test_dijkstra_path_between_poles_lies_on_the_axis(d):
    g, c, poles = _sphere_poles(d)
    s = fr.boussinesq_field(g.points, poles, np.array([[0, 0, -1.0], [0, 0, 1.0]]), min_distance=H)
    cost = np.full(g.mask.shape, np.inf)
    cost[g.mask] = fr.stress_cost(s)
    a, b = fr.snap_to_grain(g, poles)
    path, _ = fr.shortest_path(cost, a, b)
    pts = g.to_grid(path)
    off_axis = np.linalg.norm((pts - c)[:, :2], axis=1) / H
    assert off_axis.max() <= 1.0
    assert path.shape[0] >= d - 1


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


# --------------------------------------------------------------------------- sheet


def _plane_fit(points):
    m = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - m)
    return m, vt[2]


@pytest.mark.parametrize("d", [41, 44])
def test_sheet_of_sphere_loaded_at_poles_is_a_plane_through_both_poles(d):
    g, c, poles = _sphere_poles(d)
    _, _, _, _, sheet = _couple(g, poles, [[0, 0, -1.0], [0, 0, 1.0]])
    x = sheet.surface()[sheet.inside]
    m, n = _plane_fit(x)
    assert np.abs((x - m) @ n).max() <= H  # a plane within a voxel
    assert np.abs((poles - m) @ n).max() <= H  # through both poles
    assert abs(n[2]) < 1e-6  # containing the load axis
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
    _, _, path, _, sheet = _couple(g, pts, forces)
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


def test_sheet_follows_a_band_of_low_cost_by_the_recursion():
    # a box, a straight spine along axis 0 at the mid-height, and a stress band along the
    # tilted plane w = 0.4 v through the spine: the sheet must follow the band
    mask = np.zeros((24, 40, 40), dtype=bool)
    mask[2:22, 2:38, 2:38] = True
    g = _grain(mask)
    path = np.array([[i, 21, 21] for i in range(3, 23)])
    rel = g.index - [0, 21, 21]
    band = np.exp(-((rel[:, 2] - 0.4 * rel[:, 1]) ** 2) / 2.0)
    s = band  # any stress scale: the cost is normalised
    cost = np.full(g.mask.shape, np.inf)
    cost[g.mask] = fr.stress_cost(s)
    # one angle, (k + ½)π/1 = π/2: e3 = e1 × p = axis 0 × axis 1 = axis 2
    sheet = fr.fracture_sheet(g, path, s, cost, n_angles=1, smoothing=0.0)
    np.testing.assert_allclose(sheet.frame[:, 2], [0, 0, 1], atol=1e-12)
    uu, vv = np.meshgrid(sheet.u, sheet.v, indexing="ij")
    want = 0.4 * vv  # local v is along grid axis 1 (e2 = e3 × e1)
    err = np.abs(sheet.height - want)[sheet.inside] / H
    assert err.max() <= 1.0


def test_equal_costs_give_the_flattest_sheet_even_near_outside_cells():
    # an L-shaped grain with uniform stress: no cost difference anywhere inside, so the
    # penalty makes the sheet a plane, and the grain's outline must not bend it
    mask = np.zeros((20, 30, 30), dtype=bool)
    mask[1:19, 1:29, 1:12] = True
    mask[1:19, 1:12, 1:29] = True
    g = _grain(mask)
    path = np.array([[i, 6, 6] for i in range(2, 19)])
    s = np.ones(g.n_voxels)
    cost = np.full(g.mask.shape, np.inf)
    cost[g.mask] = fr.stress_cost(s)
    for n_angles in (1, 12):
        sheet = fr.fracture_sheet(g, path, s, cost, n_angles=n_angles)
        spine_w = sheet.local(sheet.spine)[0, 2]
        np.testing.assert_allclose(sheet.height, spine_w, atol=1e-9)


def test_plane_is_the_one_of_highest_mean_stress_and_deterministic():
    mask = grains.ellipsoid((16.0, 10.0, 6.0))
    g = _grain(mask)
    c = g.points.mean(axis=0)
    pts = np.array([c + [0, 0, 6.5 * H], c - [0, 0, 6.5 * H]])
    forces = [[0, 0, -1.0], [0, 0, 1.0]]
    s, cost, path, _, sheet = _couple(g, pts, forces, n_angles=8)
    # brute force over the same angles
    e1 = sheet.frame[:, 0]
    a = g.to_index(sheet.origin[None, :])[0]
    rel = g.index - a
    p, q = fr._perpendicular_basis(e1)
    means = []
    for k in range(8):
        phi = math.pi * (k + 0.5) / 8
        e3 = math.cos(phi) * p + math.sin(phi) * q
        sel = np.abs(rel @ e3) <= 0.5
        means.append(s[sel].mean())
    assert sheet.mean_stress == pytest.approx(max(means), rel=1e-12)
    # loaded across its thinnest axis, the grain is cut across its longest one
    assert abs(sheet.frame[0, 2]) > 0.9
    again = _couple(g, pts, forces, n_angles=8)[-1]
    np.testing.assert_array_equal(again.height, sheet.height)
    assert again.angle == sheet.angle


def test_sheet_kernel_matches_numpy_reference():
    mask = grains.angular_grain(22, angularity=0.8, seed=9)
    g = _grain(mask)
    idx = g.index.astype(np.float64)
    pts = g.to_grid(g.index[[np.argmax(idx @ [0.2, 0.3, 1.0]), np.argmax(idx @ [0.1, -0.4, -1.0])]])
    forces = np.array([[0.5, 0.2, -1.0], [-0.3, 0.4, 1.0]])
    s, cost, path, _, sheet = _couple(g, pts, forces, smoothing=0.0)
    ref = fr.fracture_sheet(g, path, s, cost, ends=pts, smoothing=0.0, _reference=True)
    np.testing.assert_allclose(sheet.height, ref.height, rtol=0, atol=1e-12 * H)
    assert np.ptp(sheet.height) > H  # a case where the recursion does bend the sheet
    # the cost sampler: inside points are trilinear, outside corners take inside means
    cost_box = np.where(g.mask, 1.0 + np.arange(g.mask.size).reshape(g.mask.shape) % 7, np.inf)
    q = np.random.default_rng(0).uniform(-1, np.array(g.mask.shape), size=(300, 3))
    want = fr._sample_numpy(cost_box, 9.0, q)
    got = np.array([fr._sample(cost_box, 9.0, *x) for x in q])
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_sheet_input_errors():
    g = _grain(grains.sphere(10))
    s = np.ones(g.n_voxels)
    cost = np.where(g.mask, 1.0, np.inf)
    with pytest.raises(ValueError, match="path"):
        fr.fracture_sheet(g, np.zeros((1, 3), dtype=int), s, cost)
    with pytest.raises(ValueError, match="one value per grain voxel"):
        fr.fracture_sheet(g, g.index[:2], s[:-1], cost)
    with pytest.raises(ValueError, match="n_angles"):
        fr.fracture_sheet(g, g.index[:2], s, cost, n_angles=0)


def test_demo_writes_a_picture(tmp_path):
    out = tmp_path / "demo.png"
    assert fracture_demo.main(["--demo", str(out), "--size", "32"]) == 0
    assert out.stat().st_size > 10_000
