"""Several sheets in one breakage: several strong contacts (the paper's coupling), and pieces that fail at once (the cascade)."""

import numpy as np
import pytest

from idem_yade import runner as sim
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


def _chord(d, force, angle_deg=40.0):
    """Two loads pressing along a chord near the top of a sphere, at ±angle from its pole."""
    r = 0.5 * d * H
    a = np.radians(angle_deg)
    return (r * np.array([[np.sin(a), 0, np.cos(a)], [-np.sin(a), 0, np.cos(a)]]),
            np.array([[-force, 0, 0], [force, 0, 0]]))


def _tresca(p, pts, frc):
    return bk.check_criterion(p, pos=np.zeros(3), points=pts, forces=frc, strength=1.0).stresses.tresca


@pytest.mark.parametrize("d", [32, 48])
def test_halves_of_a_split_sphere_share_its_poles_evenly_and_hold(d):
    """A sphere split between its poles: each half carries half of each pole's patch (its disc
    is cut through its middle by the sheet itself, not by the voxel faces beside it), so at
    the instant the sphere fails its halves carry its stress while Eq. 16 makes them 2^(1/3)
    times stronger (m = 3): they hold, however far past its strength the check found the
    sphere."""
    p = _sphere(d)
    F = 40.0
    pts, frc = _poles(d, F)
    radii = np.full(2, 3 * H)
    for past in (1.05, 3.0):
        res = _brk(p, pts, frc, strength=_tresca(p, pts, frc) / past, radii=radii, cascade=True,
                   min_fragment_fraction=0.02)
        assert res.mechanism == "splitting" and len(res.fragments) == 2 and res.rebroken == 0
    shares = list(bk._fragment_loads(res, fr.GrainVoxels.from_particle(p), pts, frc, radii))
    assert [k for k, *_ in shares] == [0, 1]
    f_half = np.array([s[2] for s in shares])  # (half, pole, 3)
    np.testing.assert_allclose(np.linalg.norm(f_half, axis=2), 0.5 * F, rtol=0.05)
    np.testing.assert_allclose(f_half.sum(axis=0), frc, rtol=1e-12, atol=1e-12 * F)


@pytest.mark.parametrize("d", [32, 48])
def test_a_cap_that_takes_half_the_load_breaks_in_the_same_event(d):
    """Two loads pressing along a chord cut a cap off the sphere, and the cap carries half of
    each on a twelfth of the volume: it fails at once, and the event is a fragmentation into
    the sphere's body and the cap's two halves (one generation: a chip). Voxels, mass and
    momentum are conserved through the generations, and the resolution changes none of it."""
    p = _sphere(d)
    pts, frc = _chord(d, 30.0)
    v, w = np.array([0.2, -0.1, 0.05]), np.array([30.0, 10.0, -20.0])
    kw = dict(strength=_tresca(p, pts, frc) / 1.05, radii=np.full(2, 3 * H), vel=v, angvel=w,
              min_fragment_fraction=0.01)
    one = _brk(p, pts, frc, **kw)
    res = _brk(p, pts, frc, cascade=True, **kw)
    assert one.mechanism == "chipping" and len(one.fragments) == 2
    assert res.mechanism == "fragmentation" and len(res.fragments) == 3 and res.rebroken == 1
    m = np.sort([f.mass for f in res.fragments]) / p.mass
    body = max(f.mass for f in one.fragments) / p.mass
    assert m[2] == pytest.approx(body, abs=1e-12)  # the body holds; the cap broke
    assert 0.05 < 1 - body < 0.1 and m[0] > 0.35 * (1 - body)  # the cap in two halves
    assert len(res.couples) == len(res.sheets) == len(res.paths) == len(res.field_members) == 2
    assert max(max(c) for c in res.couples) < res.loads.n
    fines = res.fines if res.fines is not None else fg.FinesPart.empty(np.zeros(3))
    assert sum(f.n_voxels for f in res.fragments) + fines.n_voxels == p.n_voxels
    assert abs(sum(f.mass for f in res.fragments) + fines.mass - p.mass) <= 1e-12 * p.mass
    mom = sum(f.mass * f.vel for f in res.fragments) + fines.momentum
    np.testing.assert_allclose(mom, p.mass * v, rtol=1e-9)
    vox = np.concatenate([np.rint(f.particle.voxel_centres("grid") / H) for f in res.fragments])
    assert np.unique(vox, axis=0).shape[0] == vox.shape[0]  # no voxel in two fragments


def test_the_engines_turn_the_cascade_on_and_bad_values_are_refused():
    assert sim.breakage_config(SingleSphereSetup()).cascade is True
    assert sim.breakage_config(ThreeParticleSetup()).cascade is True
    assert bk.BreakageConfig().cascade is False  # one generation per call of break_particle
    with pytest.raises(ValueError, match="cascade must be True or False, got 'yes'"):
        bk.BreakageConfig(cascade="yes")
