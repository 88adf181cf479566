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


def test_sphere_volume_area_sphericity(sphere40):
    r = 20.0 * H
    assert abs(sphere40.volume / (4.0 / 3.0 * math.pi * r ** 3) - 1.0) < 0.01
    assert abs(sphere40.surface_area / (4.0 * math.pi * r ** 2) - 1.0) < 0.03
    assert 0.97 < sphere40.sphericity <= 1.0
    assert abs(sphere40.roughness - 1.0) < 0.01
    assert 0.99 < sphere40.convexity <= 1.0
    assert abs(sphere40.aspect_ratio - 1.0) < 0.02
    assert sphere40.elongation < 1.01 and sphere40.flatness < 1.01
    np.testing.assert_allclose(sphere40.principal_axes, 40.0 * H, rtol=0.01)


def test_raw_mesh_overestimates_sphere_area():
    # One-sided: the staircase of the unsmoothed mask has more area than the ball.
    area = shape.surface_area(grains.sphere(40), 1.0, sigma=0)
    assert area > 4.0 * math.pi * 20.0 ** 2


@pytest.mark.parametrize("seed", [None, 0, 1])
def test_two_to_one_ellipsoid_elongation(seed):
    rotation = None if seed is None else _rotation(seed)
    mask = grains.ellipsoid((24, 12, 12), rotation=rotation)
    d = shape.describe(mask, H)
    assert abs(d.elongation / 2.0 - 1.0) < 0.03
    assert abs(d.flatness - 1.0) < 0.03
    assert abs(d.aspect_ratio / 0.5 - 1.0) < 0.05
    np.testing.assert_allclose(d.principal_axes, np.array([48, 24, 24]) * H, rtol=0.03)
    assert d.sphericity < 0.95  # analytic value for a 2:1:1 prolate spheroid: 0.93


def test_ellipsoid_axes_match_functions():
    mask = grains.ellipsoid((20, 15, 8), rotation=_rotation(3))
    semi, axes = shape.principal_semi_axes(mask, H)
    np.testing.assert_allclose(semi, np.array([20, 15, 8]) * H, rtol=0.03)
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-12)
    assert abs(shape.elongation(mask, H) - 20 / 15) < 0.03
    assert abs(shape.flatness(mask, H) - 15 / 8) < 0.05


@pytest.mark.parametrize("seed", [None, 0, 1])
def test_cube_convexity_and_aspect_ratio(seed):
    rotation = None if seed is None else _rotation(seed)
    mask = _box((15, 15, 15), rotation)
    d = shape.describe(mask, H)
    assert 0.97 < d.convexity <= 1.0
    assert abs(d.aspect_ratio - 1.0) < 0.02
    assert abs(d.roughness - 1.0) < 0.01


@pytest.mark.parametrize("seed", [None, 0])
def test_box_aspect_ratio(seed):
    # Sides 48 : 24 : 12 (rotation-invariant, axes along the principal axes).
    rotation = None if seed is None else _rotation(seed)
    d = shape.describe(_box((24, 12, 6), rotation), H)
    assert abs(d.aspect_ratio / 0.25 - 1.0) < 0.05
    assert abs(d.elongation - 2.0) < 0.03 and abs(d.flatness - 2.0) < 0.03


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
    assert d.roughness > 1.03  # measured 1.07
    assert d.convexity < 0.95  # measured 0.91


def test_units_scale_and_ratios_do_not():
    mask = grains.angular_grain(24, seed=1)
    a, b = shape.describe(mask, 1.0), shape.describe(mask, H)
    assert math.isclose(b.volume, a.volume * H ** 3, rel_tol=1e-12)
    assert math.isclose(b.surface_area, a.surface_area * H ** 2, rel_tol=1e-12)
    for name in ("sphericity", "elongation", "flatness", "aspect_ratio", "roughness", "convexity"):
        assert math.isclose(getattr(a, name), getattr(b, name), rel_tol=1e-12)


def test_single_functions_agree_with_describe():
    mask = grains.angular_grain(24, angularity=1.0, seed=2)
    d = shape.describe(mask, H)
    for fn in (shape.volume, shape.surface_area, shape.sphericity, shape.elongation,
               shape.flatness, shape.aspect_ratio, shape.roughness, shape.convexity):
        assert math.isclose(fn(mask, H), getattr(d, fn.__name__), rel_tol=1e-12)
    assert set(d.as_dict()) == {f.name for f in dataclasses.fields(d)}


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
