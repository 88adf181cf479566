"""Several sheets in one breakage: several strong contacts (the paper's coupling), and pieces that fail at once (the cascade)."""

import numpy as np
import pytest

from idem_yade import simulation as sim
from idem_yade.breakage import breaker as bk
from idem_yade.breakage import fracture as fr
from idem_yade.breakage import fragment as fg
from idem_yade.experiments.setups import SingleSphereSetup, ThreeParticleSetup
from idem_yade.particles import grains
from idem_yade.particles.particle import ImageParticle

H = 1e-5
RHO = 2650.0


def _sphere(d):
    return ImageParticle.from_mask(grains.sphere(d), H, density=RHO)


def _brk(p, points, forces, *, strength, radii=None, vel=(0, 0, 0), angvel=(0, 0, 0), **cfg):
    return bk.break_particle(p, pos=np.zeros(3), rot=np.eye(3), vel=np.asarray(vel, float),
                             angvel=np.asarray(angvel, float), patch_points=points, patch_forces=forces,
                             patch_radii=radii, strength=strength, config=bk.BreakageConfig(**cfg))


def _in_plane(d, angles_deg, magnitudes):
    """Points on the equator of a sphere of d voxels (world = body frame), forces toward its centre."""
    r = 0.5 * d * H
    a = np.radians(angles_deg)
    u = np.c_[np.cos(a), np.sin(a), np.zeros(a.size)]
    return r * u, -np.asarray(magnitudes, float)[:, None] * u


def test_a_grain_with_three_strong_contacts_breaks_into_three_pieces_along_the_stress():
    """Three contacts of equal force at 120° (a grain in a pack): the strongest is paired with
    each other one (§2.2.1), two sheets, each through its couple's contacts, three pieces
    or more; with the third contact weak (below the coupling fraction) one sheet, two pieces."""
    d = 40
    p = _sphere(d)
    pts, frc = _in_plane(d, [90.0, 210.0, 330.0], [30.0, 30.0, 30.0])
    res = _brk(p, pts, frc, strength=1e6)
    assert res.broken, res.reason
    assert res.couples == ((0, 1), (0, 2)) and len(res.sheets) == 2
    assert res.mechanism == "fragmentation" and len(res.fragments) >= 3
    assert sum(f.n_voxels for f in res.fragments) == p.n_voxels
    m = np.sort([f.mass for f in res.fragments])[::-1]
    assert m[2] > 0.2 * p.mass  # three large pieces (and wedges where the sheets meet at the strongest contact)
    # each path runs from one of its couple's contacts to the other, in the plane of the
    # loads (where the Boussinesq stress is) within two voxels
    for (i, j), path in zip(res.couples, res.path_points):
        ends = sorted((np.linalg.norm(path[[0, -1]] - pts[i], axis=1).min(),
                       np.linalg.norm(path[[0, -1]] - pts[j], axis=1).min()))
        assert ends[1] <= 2.5 * H
        assert np.abs(path[:, 2]).max() <= 2.0 * H
    # the third contact at a third of the others: below the fraction 0.5, one sheet, two pieces
    pts, frc = _in_plane(d, [90.0, 270.0, 0.0], [30.0, 30.0, 10.0])
    res = _brk(p, pts, frc, strength=1e6)
    assert res.couples == ((0, 1),) and len(res.sheets) == 1 and len(res.fragments) == 2


def _poles(d, force):
    r = 0.5 * d * H
    return np.array([[0, 0, r], [0, 0, -r]]), np.array([[0, 0, -force], [0, 0, force]])


@pytest.mark.parametrize("d", [32, 48])
def test_pieces_that_fail_under_their_share_of_the_load_break_in_the_same_event(d):
    """A sphere split between its poles: each half carries half of each pole's patch (its disc
    is cut through its middle), so its stress is the sphere's while its strength is 2^(1/3)
    times higher (Eq. 16, m = 3). Just above the criterion, the halves hold: a split. Far
    above it, they break at once, and their pieces: fragmentation, in one event."""
    p = _sphere(d)
    F = 40.0
    pts, frc = _poles(d, F)
    radii = np.full(2, 3 * H)
    tresca = bk.check_criterion(p, pos=np.zeros(3), points=pts, forces=frc, strength=1.0).stresses.tresca
    cfg = dict(cascade=True, min_fragment_fraction=0.02)

    near = _brk(p, pts, frc, strength=tresca / 1.1, radii=radii, **cfg)
    assert near.mechanism == "splitting" and len(near.fragments) == 2 and near.rebroken == 0

    v, w = np.array([0.2, -0.1, 0.05]), np.array([30.0, 10.0, -20.0])
    far = _brk(p, pts, frc, strength=tresca / 3.0, radii=radii, vel=v, angvel=w, **cfg)
    one = _brk(p, pts, frc, strength=tresca / 3.0, radii=radii, vel=v, angvel=w, min_fragment_fraction=0.02)
    assert one.mechanism == "splitting" and len(one.fragments) == 2  # without the cascade: one generation
    assert far.broken and far.mechanism == "fragmentation" and len(far.fragments) >= 3
    assert far.rebroken >= 2  # both halves
    # the halves' shares of the poles: about half of each pole force each (the patch's disc
    # cut through its middle, whatever the resolution), adding up to the whole
    shares = list(bk._fragment_loads(one, fr.GrainVoxels.from_particle(p), pts, frc, radii))
    assert [k for k, *_ in shares] == [0, 1]
    f_half = np.array([s[2] for s in shares])  # (half, pole, 3)
    np.testing.assert_allclose(np.linalg.norm(f_half, axis=2), 0.5 * F, rtol=0.1)
    np.testing.assert_allclose(f_half.sum(axis=0), frc, rtol=1e-12, atol=1e-12 * F)
    assert len(far.couples) == len(far.sheets) == len(far.paths) == len(far.field_members)
    assert max(max(c) for c in far.couples) < far.loads.n
    # every voxel once: in a fragment or in the fines; mass and momentum conserved
    fines = far.fines if far.fines is not None else fg.FinesPart.empty(np.zeros(3))
    assert sum(f.n_voxels for f in far.fragments) + fines.n_voxels == p.n_voxels
    assert abs(sum(f.mass for f in far.fragments) + fines.mass - p.mass) <= 1e-12 * p.mass
    mom = sum(f.mass * f.vel for f in far.fragments) + fines.momentum
    np.testing.assert_allclose(mom, p.mass * v, rtol=1e-9)
    assert min(f.n_voxels for f in far.fragments) >= far.minimum.voxels
    # the voxels of the fragments do not overlap
    vox = np.concatenate([np.rint(f.particle.voxel_centres("grid") / H) for f in far.fragments])
    assert np.unique(vox, axis=0).shape[0] == vox.shape[0]


def test_the_engines_turn_the_cascade_on_and_bad_values_are_refused():
    assert sim.breakage_config(SingleSphereSetup()).cascade is True
    assert sim.breakage_config(ThreeParticleSetup()).cascade is True
    assert bk.BreakageConfig().cascade is False  # one generation per call of break_particle
    with pytest.raises(ValueError, match="cascade must be True or False, got 'yes'"):
        bk.BreakageConfig(cascade="yes")
