"""Signed distance field and trilinear interpolation (docs/design.md §3)."""

import numpy as np
import pytest

from idem_yade.particles import field


def _ball(diameter_vox, pad=2):
    n = int(np.ceil(diameter_vox)) + 2 * pad
    c = (n - 1) / 2.0
    x = np.arange(n) - c
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    return X**2 + Y**2 + Z**2 <= (diameter_vox / 2.0) ** 2, c


def test_signed_distance_matches_exact_sphere():
    R = 20.0
    h = 1.0e-5
    mask, c = _ball(2 * R)
    pad = 4
    d = field.signed_distance(mask, h, pad=pad)
    assert d.shape == tuple(s + 2 * pad for s in mask.shape)
    idx = np.indices(d.shape).reshape(3, -1).T - pad
    r = np.linalg.norm(idx - c, axis=1)
    exact = (R - r) * h
    err = np.abs(d.ravel() - exact) / h
    # the raw field: within half a voxel of the exact distance everywhere in the grid
    assert err.max() < 0.5
    # sign convention: positive inside
    assert d[tuple(np.round([c + pad] * 3).astype(int))] > 0
    assert d[0, 0, 0] < 0


def test_smoothed_field_matches_exact_sphere_near_surface():
    """The field contacts read: within 0.3 voxel of the exact distance within one voxel
    of the surface, within one voxel over the contact band (3 sigma either side)."""
    R = 20.0
    sigma = 2.0
    mask, c = _ball(2 * R)
    pad = 8
    d = field.smooth(field.signed_distance(mask, 1.0, pad=pad), sigma, curvature_correction=True, voxel_size=1.0)
    idx = np.indices(d.shape).reshape(3, -1).T - pad
    exact = R - np.linalg.norm(idx - c, axis=1)
    err = np.abs(d.ravel() - exact)
    assert err[np.abs(exact) <= 1.0].max() < 0.3
    assert err[np.abs(exact) <= 3 * sigma].max() < 1.0
    # without the correction the zero level shrinks by about sigma²/R
    plain = field.smooth(field.signed_distance(mask, 1.0, pad=pad), sigma)
    surf = np.abs(exact) <= 0.5
    assert np.mean(plain.ravel()[surf] - exact[surf]) == pytest.approx(-(sigma**2) / R, abs=0.05)
    assert abs(np.mean(d.ravel()[surf] - exact[surf])) < 0.03


@pytest.mark.parametrize("kernel", [field.trilinear, field.trilinear_numpy])
def test_trilinear_reproduces_linear_field_and_gradient(kernel):
    rng = np.random.default_rng(1)
    h = 2.5e-6
    origin = np.array([1e-4, -3e-5, 2e-5])
    shape = (7, 9, 6)
    a = rng.normal(size=3)
    b = 0.3
    pts_grid = origin + h * np.indices(shape).reshape(3, -1).T
    f = (pts_grid @ a + b).reshape(shape)
    upper = origin + h * (np.array(shape) - 1)
    q = origin + rng.random((500, 3)) * (upper - origin)
    q = np.vstack([q, origin, upper])  # corners of the box are inside
    v, g = kernel(f, origin, h, q)
    np.testing.assert_allclose(v, q @ a + b, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g, np.broadcast_to(a, g.shape), rtol=1e-9, atol=1e-9)


def test_trilinear_numba_matches_numpy_reference():
    rng = np.random.default_rng(7)
    f = rng.normal(size=(11, 8, 13))
    origin = np.array([-1.0, 0.5, 2.0])
    h = 0.25
    # points inside, on faces, and outside the box
    q = origin + rng.uniform(-0.5, 1.2, size=(2000, 3)) * (np.array(f.shape) - 1) * h
    v1, g1 = field.trilinear(f, origin, h, q)
    v2, g2 = field.trilinear_numpy(f, origin, h, q)
    inside = v2 != field.OUTSIDE
    assert 0 < inside.sum() < len(q)
    np.testing.assert_array_equal(v1 == field.OUTSIDE, ~inside)
    np.testing.assert_allclose(v1[inside], v2[inside], rtol=1e-12, atol=1e-12 * np.abs(f).max())
    np.testing.assert_allclose(g1, g2, rtol=1e-12, atol=1e-12 * np.abs(f).max() / h)
    assert np.all(g1[~inside] == 0.0)


def test_trilinear_interpolates_grid_values_exactly():
    rng = np.random.default_rng(3)
    f = rng.normal(size=(5, 6, 7))
    idx = np.indices(f.shape).reshape(3, -1).T
    v, _ = field.trilinear(f, np.zeros(3), 1.0, idx.astype(float))
    np.testing.assert_allclose(v, f.ravel(), rtol=0, atol=1e-14)


@pytest.mark.parametrize(
    "mask, h, msg",
    [
        (np.zeros((4, 4, 4), bool), 1.0, "empty"),
        (np.ones((4, 4), bool), 1.0, "3-D"),
        (np.ones((4, 4, 4), bool), float("nan"), "voxel_size"),
        (np.ones((4, 4, 4), bool), -1.0, "voxel_size"),
        (np.ones((4, 4, 4), np.uint8), 1.0, "bool"),
    ],
)
def test_signed_distance_rejects_bad_input(mask, h, msg):
    with pytest.raises(ValueError, match=msg):
        field.signed_distance(mask, h)


def test_query_rejects_bad_shapes():
    f = np.zeros((3, 3, 3))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        field.trilinear(f, np.zeros(3), 1.0, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="at least 2"):
        field.trilinear(np.zeros((1, 3, 3)), np.zeros(3), 1.0, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="sigma"):
        field.smooth(f, -1.0)


@pytest.mark.parametrize("make", ["sphere", "angular"])
def test_redistanced_field_has_a_unit_gradient_at_the_surface_and_keeps_the_sign(make):
    """0.75 mm grains at 48 voxels, σ = 1 voxel: the smoothed field's trilinear |∇D| at the
    surface nodes is about 0.9; the re-distanced field's is 1 within 1.5 % on average
    (measured 1.008) and within 5 % at 90 % of the nodes (issue 27's target: 1 within 2 %
    near the surface, on average). It is the field over one number, so it keeps the sign
    and the zero level exactly, and a node's depth read 2 µm inside along its normal is
    2 µm within 3 % (the smoothed field: 10 % short)."""
    from idem_yade.particles import grains
    from idem_yade.particles.particle import ImageParticle

    h = 0.75e-3 / 48
    mask = grains.sphere(48) if make == "sphere" else grains.angular_grain(48, angularity=0.6, elongation=1.3, seed=1)
    p = ImageParticle.from_mask(mask, h, density=2650.0)
    d2 = field.redistance(p.field, h)
    assert d2.shape == p.field.shape
    assert np.array_equal(np.sign(d2), np.sign(p.field))
    grid = p.body_to_grid(p.nodes)
    g_old = np.linalg.norm(field.trilinear(p.field, p.field_origin, h, grid)[1], axis=1)
    assert 0.88 < g_old.mean() < 0.93
    g = np.linalg.norm(field.trilinear(d2, p.field_origin, h, grid)[1], axis=1)
    assert abs(g.mean() - 1.0) < 0.015
    assert np.mean(np.abs(g - 1.0) < 0.05) > 0.90
    ratio = p.field[d2 != 0.0] / d2[d2 != 0.0]
    assert np.ptp(ratio) < 1e-12 * ratio[0]
    inward = grid - 2e-6 * (p.normals @ p.axes.T)
    depth = field.trilinear(d2, p.field_origin, h, inward)[0] - field.trilinear(d2, p.field_origin, h, grid)[0]
    assert np.mean(depth) == pytest.approx(2e-6, rel=0.03)


def test_redistance_refuses_bad_input():
    mask, _ = _ball(20.0, pad=0)
    h = 1e-5
    d = field.smooth(field.signed_distance(mask, h, pad=6), 1.0)
    with pytest.raises(ValueError, match="band"):
        field.redistance(d, h, band=0.0)
    with pytest.raises(ValueError, match="voxel_size"):
        field.redistance(d, -1.0)
    with pytest.raises(ValueError, match="3-D"):
        field.redistance(d[0], h)
