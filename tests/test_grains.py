"""Tests of idem_yade.particles.grains: analytic masks, the angular-grain generator, loaders."""

import math
import re

import h5py
import numpy as np
import pytest
import tifffile
from scipy import ndimage

from idem_yade.particles import grains
from idem_yade.particles import shape

CONN26 = np.ones((3, 3, 3), dtype=bool)


def _rotation(seed):
    """A seeded proper rotation matrix (QR of a Gaussian matrix, det +1)."""
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _touches_border(mask):
    return any(np.take(mask, idx, axis=a).any() for a in range(3) for idx in (0, -1))


def _equivalent_diameter(mask):
    return (6.0 * np.count_nonzero(mask) / math.pi) ** (1.0 / 3.0)


# ---------------------------------------------------------------------------
# sphere, ellipsoid
# ---------------------------------------------------------------------------

def test_sphere_40_volume_within_1_percent():
    mask = grains.sphere(40)
    assert mask.dtype == bool and mask.shape == (40, 40, 40)
    exact = 4.0 / 3.0 * math.pi * 20.0 ** 3
    assert abs(mask.sum() / exact - 1.0) < 0.01
    # Centred: symmetric under every axis flip.
    for axis in range(3):
        np.testing.assert_array_equal(mask, np.flip(mask, axis=axis))


def test_sphere_pad_adds_background():
    mask = grains.sphere(21, pad=3)
    assert mask.shape == (27, 27, 27)
    np.testing.assert_array_equal(mask[3:-3, 3:-3, 3:-3], grains.sphere(21))
    assert not _touches_border(mask)


def test_ellipsoid_axis_aligned_is_tight_and_exact():
    a = (30.0, 20.0, 12.0)
    mask = grains.ellipsoid(a)
    assert mask.shape == (60, 40, 24)
    # Every voxel centre obeys the definition |x / a| <= 1.
    x = [np.arange(n) - (n - 1) / 2.0 for n in mask.shape]
    x0, x1, x2 = np.meshgrid(*x, indexing="ij")
    inside = (x0 / a[0]) ** 2 + (x1 / a[1]) ** 2 + (x2 / a[2]) ** 2 <= 1.0
    np.testing.assert_array_equal(mask, inside)
    # Tight: each face of the grid holds inside voxels.
    assert all(np.take(mask, i, axis=ax).any() for ax in range(3) for i in (0, -1))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rotated_ellipsoid_volume_within_1_percent_and_contained(seed):
    a = np.array([30.0, 20.0, 12.0])
    r = _rotation(seed)
    mask = grains.ellipsoid(a, rotation=r)
    exact = 4.0 / 3.0 * math.pi * a.prod()
    assert abs(mask.sum() / exact - 1.0) < 0.01
    # Contained: a padded grid adds no inside voxel beyond the tight one.
    padded = grains.ellipsoid(a, rotation=r, pad=2)
    assert padded.sum() == mask.sum()
    # The point set follows |(R^T x) / a| <= 1 (spot check on the grid).
    x = np.argwhere(padded) - (np.array(padded.shape) - 1) / 2.0
    assert np.all((((x @ r) / a) ** 2).sum(axis=1) <= 1.0 + 1e-12)


def test_ellipsoid_rejects_bad_arguments():
    with pytest.raises(ValueError, match="-1"):
        grains.ellipsoid((10, -1, 5))
    with pytest.raises(ValueError, match="nan"):
        grains.ellipsoid((10, float("nan"), 5))
    with pytest.raises(ValueError, match="shape"):
        grains.ellipsoid((10, 5))
    with pytest.raises(ValueError, match="orthogonal"):
        grains.ellipsoid((10, 5, 5), rotation=np.diag([1.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="3x3"):
        grains.ellipsoid((10, 5, 5), rotation=np.eye(2))
    with pytest.raises(ValueError, match="0"):
        grains.sphere(0)


# ---------------------------------------------------------------------------
# angular_grain
# ---------------------------------------------------------------------------

def test_angular_grain_deterministic_for_a_seed():
    a = grains.angular_grain(40, angularity=0.7, seed=11)
    b = grains.angular_grain(40, angularity=0.7, seed=11)
    c = grains.angular_grain(40, angularity=0.7, seed=12)
    assert a.dtype == bool
    assert a.shape == b.shape and np.array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(diameter_vox=64, angularity=0.0, seed=0),
        dict(diameter_vox=64, angularity=1.0, seed=1),
        dict(diameter_vox=40, angularity=0.5, seed=2, elongation=2.0),
        dict(diameter_vox=40, angularity=1.0, seed=3, elongation=1.5, flatness=2.0),
        dict(diameter_vox=40, angularity=1.0, seed=4, n_faces=4),
        dict(diameter_vox=6, angularity=0.8, seed=5),
    ],
)
def test_angular_grain_is_one_solid_of_the_requested_size(kwargs):
    mask = grains.angular_grain(**kwargs)
    _, n = ndimage.label(mask, structure=CONN26)
    assert n == 1
    np.testing.assert_array_equal(ndimage.binary_fill_holes(mask), mask)
    assert not _touches_border(mask)
    d = kwargs["diameter_vox"]
    assert abs(_equivalent_diameter(mask) / d - 1.0) < 0.05


def test_angular_grain_pad():
    mask = grains.angular_grain(20, seed=0, pad=4)
    for axis in range(3):
        occupied = np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != axis)))
        assert occupied[0] == 4 and occupied[-1] == mask.shape[axis] - 5


def _mean_descriptor(name, seeds, **kwargs):
    masks = (grains.angular_grain(40, seed=s, **kwargs) for s in seeds)
    return float(np.mean([getattr(shape.describe(m, 1.0), name) for m in masks]))


def test_higher_angularity_lowers_sphericity():
    # Mean over four seeds; measured 0.990 / 0.984 / 0.897 for angularity 0 / 0.5 / 1.
    seeds = range(4)
    s0, s5, s1 = (_mean_descriptor("sphericity", seeds, angularity=a) for a in (0.0, 0.5, 1.0))
    assert s0 > s5 > s1
    assert s0 - s1 > 0.04


def test_elongation_and_flatness_parameters_shape_the_form():
    # Measured over three seeds: elongation 1.09 (parameter 1), 1.85 (parameter 2);
    # flatness 1.91 (parameter 2). The random core adds some elongation of its own and
    # the cuts take some away, so the parameter sets the form only approximately.
    seeds = range(3)
    e1 = _mean_descriptor("elongation", seeds, elongation=1.0)
    e2 = _mean_descriptor("elongation", seeds, elongation=2.0)
    assert e2 > e1 + 0.5
    assert abs(e2 / 2.0 - 1.0) < 0.15
    f2 = _mean_descriptor("flatness", seeds, flatness=2.0)
    assert f2 > 1.5
    # The long axis lies along grid axis 0 and the short one along axis 2.
    mask = grains.angular_grain(40, elongation=2.0, flatness=1.5, seed=0)
    assert mask.shape[0] > mask.shape[1] > mask.shape[2]


@pytest.mark.parametrize(
    "kwargs, value",
    [
        (dict(diameter_vox=float("nan")), "nan"),
        (dict(diameter_vox=float("inf")), "inf"),
        (dict(diameter_vox=-5.0), "-5.0"),
        (dict(diameter_vox=0.0), "0.0"),
        (dict(diameter_vox=3.5), "3.5"),
        (dict(diameter_vox=20, angularity=-0.1), "-0.1"),
        (dict(diameter_vox=20, angularity=1.5), "1.5"),
        (dict(diameter_vox=20, angularity=float("nan")), "nan"),
        (dict(diameter_vox=20, elongation=0.8), "0.8"),
        (dict(diameter_vox=20, elongation=float("nan")), "nan"),
        (dict(diameter_vox=20, flatness=0.5), "0.5"),
        (dict(diameter_vox=8, elongation=4.0, flatness=3.0), "short axis"),
        (dict(diameter_vox=20, n_faces=3), "n_faces"),
        (dict(diameter_vox=20, pad=0), "pad"),
    ],
)
def test_angular_grain_rejects_bad_arguments(kwargs, value):
    with pytest.raises(ValueError, match=re.escape(value)):
        grains.angular_grain(**kwargs)


# ---------------------------------------------------------------------------
# load_mask / save_mask
# ---------------------------------------------------------------------------

@pytest.fixture
def grain():
    return grains.angular_grain(16, seed=3)


@pytest.mark.parametrize("suffix", [".npy", ".tif", ".tiff", ".h5", ".hdf5"])
def test_save_load_round_trip(tmp_path, grain, suffix):
    path = grains.save_mask(tmp_path / f"grain{suffix}", grain)
    back = grains.load_mask(path)
    assert back.dtype == bool and back.flags.c_contiguous
    np.testing.assert_array_equal(back, grain)
    # str paths work too.
    np.testing.assert_array_equal(grains.load_mask(str(path)), grain)


def test_load_accepts_0_1_and_0_255_images(tmp_path, grain):
    np.save(tmp_path / "ones.npy", grain.astype(np.int16))
    tifffile.imwrite(tmp_path / "bytes.tif", grain.astype(np.uint8) * np.uint8(255))
    with h5py.File(tmp_path / "float.h5", "w") as f:
        f["seg"] = grain.astype(np.float32)
    for name in ("ones.npy", "bytes.tif", "float.h5"):
        np.testing.assert_array_equal(grains.load_mask(tmp_path / name), grain)


def test_non_binary_image_needs_threshold(tmp_path):
    image = np.arange(4 * 5 * 6).reshape(4, 5, 6) % 10
    np.save(tmp_path / "grey.npy", image)
    with pytest.raises(ValueError, match="10 distinct values") as err:
        grains.load_mask(tmp_path / "grey.npy")
    assert "threshold=" in str(err.value)
    mask = grains.load_mask(tmp_path / "grey.npy", threshold=6.5)
    np.testing.assert_array_equal(mask, image > 6.5)


def test_empty_and_2d_images_are_rejected(tmp_path):
    np.save(tmp_path / "empty.npy", np.zeros((5, 6, 7), dtype=np.uint8))
    with pytest.raises(ValueError, match=r"empty.*\(5, 6, 7\)"):
        grains.load_mask(tmp_path / "empty.npy")
    tifffile.imwrite(tmp_path / "slice.tif", np.ones((8, 9), dtype=np.uint8))
    with pytest.raises(ValueError, match=r"\(8, 9\)"):
        grains.load_mask(tmp_path / "slice.tif")
    with pytest.raises(ValueError, match="empty"):
        grains.save_mask(tmp_path / "empty.h5", np.zeros((3, 3, 3), dtype=bool))


def test_missing_file_and_unknown_suffix(tmp_path):
    missing = tmp_path / "nowhere" / "grain.tif"
    with pytest.raises(FileNotFoundError, match="nowhere"):
        grains.load_mask(missing)
    (tmp_path / "grain.png").write_bytes(b"")
    with pytest.raises(ValueError, match=r"\.png"):
        grains.load_mask(tmp_path / "grain.png")


def test_h5_with_two_datasets_needs_dataset(tmp_path, grain):
    path = tmp_path / "two.h5"
    with h5py.File(path, "w") as f:
        f["raw"] = grain.astype(np.uint8) * 7
        f.create_group("seg")["grain"] = grain
    with pytest.raises(ValueError, match="2 datasets") as err:
        grains.load_mask(path)
    assert "raw" in str(err.value) and "seg/grain" in str(err.value)
    np.testing.assert_array_equal(grains.load_mask(path, dataset="seg/grain"), grain)
    with pytest.raises(ValueError, match="2 distinct values"):
        grains.load_mask(path, dataset="raw")  # {0, 7} is not binary
    np.testing.assert_array_equal(grains.load_mask(path, dataset="raw", threshold=0), grain)
    with pytest.raises(ValueError, match="no dataset 'other'.*raw"):
        grains.load_mask(path, dataset="other")
