"""Property: random grains under random loads are either refused with a ValueError or break conserving mass and momentum.

Hypothesis draws blobs (unions of up to four balls, sometimes apart), voxel sizes from
1 µm to 1 cm, densities, poses, velocities and two to four loads: near the surface
(in or out by up to a few voxels), sometimes far away, sometimes in the body frame, now
and then NaN. Each example goes through ``ImageParticle.from_mask`` and
``break_particle``. Either call may refuse (ValueError); otherwise no voxel is lost or
made (exact), the fragments' masses add up to the parent's (to the round-off of a sum
of n masses, 1e-13 relative), and so do their linear momenta (Σ m v against m v, the
same round-off scaled by the largest speed). Bounded: 50 examples, derandomised (the
same examples every run), with a generous per-example deadline.
"""

from datetime import timedelta

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from idem_yade.breakage.breaker import BreakageConfig, break_particle
from idem_yade.particles import grains
from idem_yade.particles.frames import quat_to_matrix
from idem_yade.particles.particle import ImageParticle

CONFIG = BreakageConfig(min_fragment_voxels=8, n_angles=8)


@pytest.fixture(scope="module", autouse=True)
def _compiled():
    """Compile the numba kernels once, outside the examples' deadline."""
    p = ImageParticle.from_mask(grains.sphere(12), 1e-4, density=2650.0)
    r = p.bounding_radius
    break_particle(p, pos=np.zeros(3), rot=np.eye(3), vel=np.zeros(3), angvel=np.zeros(3),
                   patch_points=[[0, 0, r], [0, 0, -r]], patch_forces=[[0, 0, -1.0], [0, 0, 1.0]], strength=1e-3,
                   config=CONFIG)


@st.composite
def blobs(draw):
    n = draw(st.integers(12, 22))
    k = draw(st.integers(1, 4))
    idx = np.indices((n, n, n)).reshape(3, -1).T.astype(float)
    mask = np.zeros(n**3, dtype=bool)
    for _ in range(k):
        c = np.array([draw(st.floats(0.25 * n, 0.75 * n)) for _ in range(3)])
        r = draw(st.floats(2.0, 0.4 * n))
        mask |= np.sum((idx - c) ** 2, axis=1) <= r * r
    return mask.reshape(n, n, n)


unit = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=50, deadline=timedelta(seconds=60), derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(mask=blobs(), h=st.floats(1e-6, 1e-2), density=st.floats(100.0, 2e4), data=st.data())
def test_break_refuses_or_conserves_mass_and_momentum(mask, h, density, data):
    try:
        p = ImageParticle.from_mask(mask, h, density=density)
    except ValueError:
        return  # e.g. two separate blobs, or an empty mask: refused, with the reason
    q = np.array([data.draw(unit) for _ in range(4)]) + np.array([1e-3, 0, 0, 0])
    rot = quat_to_matrix(q / np.linalg.norm(q))
    pos = np.array([data.draw(st.floats(-1.0, 1.0)) for _ in range(3)])
    vel = np.array([data.draw(st.floats(-5.0, 5.0)) for _ in range(3)])
    angvel = np.array([data.draw(st.floats(-1e3, 1e3)) for _ in range(3)])
    m = min(data.draw(st.integers(2, 4)), p.n_nodes)
    idx = data.draw(st.lists(st.integers(0, p.n_nodes - 1), min_size=m, max_size=m, unique=True))
    nodes, normals = p.nodes[idx], p.normals[idx]
    depth = np.array([data.draw(st.floats(-1.5, 3.0)) for _ in range(m)]) * h  # in (+) or out (-) of the surface
    body_pts = nodes - depth[:, None] * normals
    how = data.draw(st.sampled_from(["world", "world", "world", "body", "far", "nan"]))
    points = pos + body_pts @ rot.T if how != "body" else body_pts
    if how == "far":  # a diameter or more away: always beyond the tolerance (5 % of it, or 2 voxels)
        points[0] += data.draw(st.floats(1.0, 100.0)) * p.equivalent_diameter * (rot @ normals[0])
    # magnitudes within a factor of two (so that loads couple), over seven decades
    mag = data.draw(st.floats(1e-3, 1e4)) * np.array([data.draw(st.floats(1.0, 2.0)) for _ in range(m)])
    forces = -(normals @ rot.T) * mag[:, None]  # pushing into the grain
    if how == "nan":
        forces[data.draw(st.integers(0, m - 1)), data.draw(st.integers(0, 2))] = np.nan
    try:
        res = break_particle(p, pos=pos, rot=rot, vel=vel, angvel=angvel, patch_points=points,
                             patch_forces=forces, strength=1e-6, config=CONFIG)
    except ValueError:
        return
    assert how in ("world", "body")  # far and NaN loads never get through
    if not res.broken:
        assert res.fragments == () and res.reason
        return
    frags = res.fragments
    assert len(frags) >= 2
    assert sum(f.particle.n_voxels for f in frags) == p.n_voxels  # no voxel lost or made: exact
    masses = np.array([f.mass for f in frags])
    assert abs(masses.sum() - p.mass) <= 1e-13 * p.mass
    momentum = sum(f.mass * np.asarray(f.vel) for f in frags)
    speed = np.linalg.norm(vel) + np.linalg.norm(angvel) * p.bounding_radius
    np.testing.assert_allclose(momentum, p.mass * vel, rtol=0, atol=1e-12 * p.mass * speed + 1e-300)
