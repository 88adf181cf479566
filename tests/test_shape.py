"""Tests of idem_yade.particles.shape against analytic shapes (Eqs. 17-20)."""

import dataclasses
import math
import re

import numpy as np
import pytest

from idem_yade.particles import grains
from idem_yade.particles import shape

H = 2.0e-5  # voxel size (m) used where units matter


def _rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _box(half_sides, rotation=None, n=None):
    """Voxels whose centres satisfy |(R^T x)_k| <= half_sides[k] (a rotated box)."""
    half = np.asarray(half_sides, dtype=float)
    r = np.eye(3) if rotation is None else rotation
    n = n or int(2 * np.ceil(np.linalg.norm(half)) + 4)
    x = np.arange(n) - (n - 1) / 2.0
    pts = np.stack(np.meshgrid(x, x, x, indexing="ij"), axis=-1)
    return np.all(np.abs(pts @ r) <= half, axis=-1)


@pytest.fixture(scope="module")
def sphere40():
    return shape.describe(grains.sphere(40), H)


def test_sphere_by_the_papers_definitions(sphere40):
    """A ball (Eqs. 17-20): elongation 1, aspect ratio 1, roughness 3/R within 3 %, sphericity 1 within 3 %."""
    r = 20.0 * H
    assert abs(sphere40.volume / (4.0 / 3.0 * math.pi * r ** 3) - 1.0) < 0.01
    assert abs(sphere40.surface_area / (4.0 * math.pi * r ** 2) - 1.0) < 0.03
    assert 1.0 <= sphere40.elongation < 1.01
    assert 1.0 <= sphere40.aspect_ratio < 1.02
    assert abs(sphere40.roughness / (3.0 / r) - 1.0) < 0.03
    assert 0.97 < sphere40.sphericity <= 1.0
    # the other descriptors, under their own names
    assert abs(sphere40.hull_area_ratio - 1.0) < 0.01
    assert 0.99 < sphere40.convexity <= 1.0
    assert sphere40.elongation_li < 1.01 and sphere40.flatness < 1.01
    np.testing.assert_allclose(sphere40.principal_axes, 40.0 * H, rtol=0.01)
    np.testing.assert_allclose(sphere40.box_sides, 40.0 * H, rtol=0.02)


@pytest.mark.parametrize("diameter", [24, 40])
def test_roughness_of_a_ball_is_3_over_r_at_any_resolution(diameter):
    """Eq. 18 is in 1/m: the same ball (R = 0.4 mm) imaged at 24 or 40 voxels gives 3/R within 3 %."""
    radius = 0.4e-3
    rough = shape.roughness(grains.sphere(diameter), 2.0 * radius / diameter)
    assert abs(rough * radius / 3.0 - 1.0) < 0.03


def test_raw_mesh_overestimates_sphere_area():
    # One-sided: the staircase of the unsmoothed mask has more area than the ball.
    area = shape.surface_area(grains.sphere(40), 1.0, sigma=0)
    assert area > 4.0 * math.pi * 20.0 ** 2


@pytest.mark.parametrize("seed", [None, 0, 1])
def test_two_to_one_ellipsoid_elongation(seed):
    """A 2:1:1 prolate spheroid, in any orientation: elongation (Eq. 17) 2, aspect ratio (Eq. 19) 2."""
    rotation = None if seed is None else _rotation(seed)
    mask = grains.ellipsoid((24, 12, 12), rotation=rotation)
    d = shape.describe(mask, H)
    assert abs(d.elongation / 2.0 - 1.0) < 0.03
    assert abs(d.elongation_li / 2.0 - 1.0) < 0.03  # L/I = L/S here: I = S
    assert abs(d.flatness - 1.0) < 0.03
    assert abs(d.aspect_ratio / 2.0 - 1.0) < 0.05
    np.testing.assert_allclose(d.principal_axes, np.array([48, 24, 24]) * H, rtol=0.03)
    assert d.sphericity < 0.95  # analytic value for a 2:1:1 prolate spheroid: 0.93


def test_ellipsoid_axes_match_functions():
    """A 20:15:8 ellipsoid: Eq. 17 is L/S = 2.5; L/I and I/S are the extra descriptors."""
    mask = grains.ellipsoid((20, 15, 8), rotation=_rotation(3))
    semi, axes = shape.principal_semi_axes(mask, H)
    np.testing.assert_allclose(semi, np.array([20, 15, 8]) * H, rtol=0.03)
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-12)
    assert abs(shape.elongation(mask, H) / (20 / 8) - 1.0) < 0.05
    assert abs(shape.elongation_li(mask, H) - 20 / 15) < 0.03
    assert abs(shape.flatness(mask, H) - 15 / 8) < 0.05


@pytest.mark.parametrize("seed", [None, 0, 1])
def test_cube_convexity_and_aspect_ratio(seed):
    rotation = None if seed is None else _rotation(seed)
    mask = _box((15, 15, 15), rotation)
    d = shape.describe(mask, H)
    assert 0.97 < d.convexity <= 1.0
    assert 1.0 <= d.aspect_ratio < 1.02
    assert abs(d.hull_area_ratio - 1.0) < 0.01
    # roughness of a cube of side a = 30 voxels: 6 a² / a³ = 6 / a, less the area its edges
    # lose to the smoothing (one-sided: measured 5.8 % at 30 voxels, 4 % at 40)
    assert -0.08 < d.roughness * 30.0 * H / 6.0 - 1.0 < 0.0


@pytest.mark.parametrize("seed", [None, 0])
def test_three_two_one_box(seed):
    """Sides 36 : 24 : 12, in any orientation: elongation (Eq. 17) 3 and aspect ratio (Eq. 19) 3."""
    rotation = None if seed is None else _rotation(seed)
    d = shape.describe(_box((18, 12, 6), rotation), H)
    assert abs(d.elongation / 3.0 - 1.0) < 0.03
    assert abs(d.aspect_ratio / 3.0 - 1.0) < 0.03
    assert abs(d.elongation_li / 1.5 - 1.0) < 0.03 and abs(d.flatness / 2.0 - 1.0) < 0.03
    np.testing.assert_allclose(d.box_sides, np.array([36, 24, 12]) * H, rtol=0.05)


def test_l_shape_convexity():
    # A 40^3 cube without a 20 x 20 x 40 corner column: V = 3/4, hull = 7/8 of the cube.
    mask = np.zeros((44, 44, 44), dtype=bool)
    mask[2:42, 2:42, 2:42] = True
    mask[22:42, 22:42, 2:42] = False
    assert abs(shape.convexity(mask, H) / (6.0 / 7.0) - 1.0) < 0.03


def test_pitted_sphere_is_rough():
    mask = grains.sphere(40, pad=2)
    centre = (np.array(mask.shape) - 1) / 2.0
    idx = np.indices(mask.shape).reshape(3, -1).T - centre
    for u in np.random.default_rng(0).normal(size=(40, 3)):
        pit = np.linalg.norm(idx - 20.0 * u / np.linalg.norm(u), axis=1) <= 4.0
        mask[pit.reshape(mask.shape)] = False
    d = shape.describe(mask, H)
    assert d.hull_area_ratio > 1.03  # measured 1.07
    assert d.convexity < 0.95  # measured 0.91


def test_units_scale_and_ratios_do_not():
    mask = grains.angular_grain(24, seed=1)
    a, b = shape.describe(mask, 1.0), shape.describe(mask, H)
    assert math.isclose(b.volume, a.volume * H ** 3, rel_tol=1e-12)
    assert math.isclose(b.surface_area, a.surface_area * H ** 2, rel_tol=1e-12)
    assert math.isclose(b.roughness, a.roughness / H, rel_tol=1e-12)  # Eq. 18 is in 1/m
    for name in ("sphericity", "elongation", "aspect_ratio", "elongation_li", "flatness", "convexity",
                 "hull_area_ratio"):
        assert math.isclose(getattr(a, name), getattr(b, name), rel_tol=1e-12)


def test_single_functions_agree_with_describe():
    mask = grains.angular_grain(24, angularity=1.0, seed=2)
    d = shape.describe(mask, H)
    for fn in (shape.volume, shape.surface_area, shape.sphericity, shape.elongation, shape.roughness,
               shape.aspect_ratio, shape.elongation_li, shape.flatness, shape.convexity, shape.hull_area_ratio):
        assert math.isclose(fn(mask, H), getattr(d, fn.__name__), rel_tol=1e-12)
    np.testing.assert_allclose(shape.bounding_box_sides(mask, H), d.box_sides, rtol=1e-12)
    assert set(d.as_dict()) == {f.name for f in dataclasses.fields(d)}
    assert shape.SCALAR_FIELDS == tuple(k for k, v in d.as_dict().items() if not isinstance(v, list))


def test_paper_descriptors_are_the_papers_formulas():
    """Eqs. 17-20 from the descriptors' own parts: L/S, A/V, max/min box side, (36 pi V^2)^(1/3)/A."""
    d = shape.describe(grains.angular_grain(28, angularity=0.8, elongation=1.4, seed=4), H)
    assert math.isclose(d.elongation, d.principal_axes[0] / d.principal_axes[2], rel_tol=1e-12)
    assert math.isclose(d.roughness, d.surface_area / d.volume, rel_tol=1e-12)
    assert math.isclose(d.aspect_ratio, d.box_sides[0] / d.box_sides[2], rel_tol=1e-12)
    assert d.elongation >= d.elongation_li >= 1.0 and d.aspect_ratio >= 1.0
    # Eq. 20 with the mesh volume, which is within 2 % of the voxel volume for this grain
    eq20 = (36.0 * math.pi * d.volume ** 2) ** (1.0 / 3.0) / d.surface_area
    assert abs(d.sphericity / eq20 - 1.0) < 0.02


def test_descriptors_are_frozen(sphere40):
    with pytest.raises(dataclasses.FrozenInstanceError):
        sphere40.volume = 0.0


@pytest.mark.parametrize("voxel_size", [0.0, -1e-5, float("nan"), float("inf")])
def test_bad_voxel_size_is_named(voxel_size):
    with pytest.raises(ValueError, match=re.escape(repr(voxel_size))):
        shape.describe(grains.sphere(8), voxel_size)


def test_bad_masks_are_rejected():
    with pytest.raises(ValueError, match=r"\(4, 5, 6\) is empty"):
        shape.describe(np.zeros((4, 5, 6), dtype=bool), H)
    with pytest.raises(ValueError, match=r"3-D.*\(4, 5\)"):
        shape.volume(np.ones((4, 5), dtype=bool), H)
    with pytest.raises(ValueError, match="0 and 1"):
        shape.volume(np.full((3, 3, 3), 2), H)
    with pytest.raises(ValueError, match="sigma"):
        shape.surface_area(grains.sphere(8), H, sigma=-1.0)



def test_tiny_fragments_are_described_with_less_smoothing():
    """A single voxel (the smallest fragment) would vanish under sigma = 1: it is smoothed less."""
    area = shape.surface_area(np.ones((1, 1, 1), dtype=bool), H)
    assert 0.5 * H * H < area <= 6.0 * H * H
    d = shape.describe(np.ones((2, 2, 1), dtype=bool), H)
    assert np.isfinite(d.sphericity) and 0.0 < d.sphericity <= 1.0
