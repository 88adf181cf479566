"""Quaternion and rotation helpers against scipy.spatial.transform.Rotation."""

import numba
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from idem_yade.particles import frames


@pytest.fixture
def quats():
    return frames.random_quat(np.random.default_rng(3), 50)


def _scipy(q):
    # scipy stores (x, y, z, w)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))


def test_matrix_matches_scipy_and_is_a_rotation(quats):
    r = frames.quat_to_matrix(quats)
    np.testing.assert_allclose(r, _scipy(quats).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-13)


def test_matrix_to_quat_round_trip(quats):
    q = frames.matrix_to_quat(frames.quat_to_matrix(quats))
    sign = np.sign(np.sum(q * quats, axis=1))[:, None]
    np.testing.assert_allclose(q, quats * sign, atol=1e-13)
    assert np.all(q[:, 0] >= 0.0)
    # near-180° rotations take the off-diagonal branches
    for axis in np.eye(3):
        q180 = frames.quat_from_axis_angle(axis, np.pi)
        back = frames.matrix_to_quat(frames.quat_to_matrix(q180))
        assert abs(abs(np.dot(back, q180)) - 1.0) < 1e-13


def test_multiply_composes_rotations(quats):
    a, b = quats[:25], quats[25:]
    ab = frames.quat_multiply(a, b)
    np.testing.assert_allclose(frames.quat_to_matrix(ab), frames.quat_to_matrix(a) @ frames.quat_to_matrix(b), atol=1e-14)
    np.testing.assert_allclose(frames.quat_multiply(a, frames.quat_conjugate(a)),
                               np.tile([1.0, 0.0, 0.0, 0.0], (25, 1)), atol=1e-14)


def test_axis_angle_rotate_and_angle():
    q = frames.quat_from_axis_angle([0.0, 0.0, 2.0], np.pi / 2)
    np.testing.assert_allclose(frames.quat_rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-15)
    assert frames.quat_angle([1.0, 0.0, 0.0, 0.0], q) == pytest.approx(np.pi / 2, abs=1e-14)
    np.testing.assert_allclose(frames.quat_rotate(q, np.eye(3)), frames.quat_to_matrix(q).T, atol=1e-15)


def test_numba_kernels_match_numpy(quats):
    @numba.njit
    def to_matrix(q, out):
        for n in range(q.shape[0]):
            frames.quat_to_matrix_nb(q[n, 0], q[n, 1], q[n, 2], q[n, 3], out[n])

    @numba.njit
    def multiply(a, b, out):
        for n in range(a.shape[0]):
            w, x, y, z = frames.quat_multiply_nb(a[n, 0], a[n, 1], a[n, 2], a[n, 3], b[n, 0], b[n, 1], b[n, 2], b[n, 3])
            out[n, 0] = w
            out[n, 1] = x
            out[n, 2] = y
            out[n, 3] = z

    out = np.empty((50, 3, 3))
    to_matrix(quats, out)
    np.testing.assert_allclose(out, frames.quat_to_matrix(quats), atol=1e-15)
    prod = np.empty((25, 4))
    multiply(quats[:25], quats[25:], prod)
    np.testing.assert_allclose(prod, frames.quat_multiply(quats[:25], quats[25:]), atol=1e-15)


def test_bad_quaternions_are_refused():
    with pytest.raises(ValueError, match="shape"):
        frames.check_quat([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        frames.check_quat([np.nan, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="unit"):
        frames.check_quat([2.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="zero"):
        frames.quat_normalize([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="axis"):
        frames.quat_from_axis_angle([0.0, 0.0, 0.0], 1.0)
