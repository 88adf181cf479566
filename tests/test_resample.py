"""Fragments too small for their parent's voxels, re-sampled finer from the parent's smooth field (issue 21, item 2)."""

import math

import numpy as np
import pytest

from idem_yade.breakage import fragment as fg
from idem_yade.breakage import resample as rs
from idem_yade.breakage.fracture import GrainVoxels
from idem_yade.mechanics.contact import ContactModel, ContactParams
from idem_yade.particles import field as fld
from idem_yade.particles import grains
from idem_yade.particles.frames import matrix_to_quat
from idem_yade.particles.particle import ImageParticle

D = 0.75e-3  # m
RHO = 2650.0


def _sphere(voxels):
    return ImageParticle.from_mask(grains.sphere(voxels), D / voxels, density=RHO)


def _cap(particle, height):
    """Labels on the particle's GrainVoxels box: 2 on the voxels whose centre is above top − height, 1 below."""
    grain = GrainVoxels.from_particle(particle)
    top = particle.centroid[2] + 0.5 * D
    labels = np.where(grain.mask, 1, 0).astype(np.int32)
    above = np.zeros_like(grain.mask)
    above[tuple(grain.index.T)] = grain.points[:, 2] > top - height
    labels[above & grain.mask] = 2
    return grain, labels


def _crop(labels, lab):
    idx = np.argwhere(labels == lab)
    lo, hi = idx.min(axis=0), idx.max(axis=0) + 1
    return (labels[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] == lab), lo


def test_resample_factor_gives_ten_voxels_across():
    assert rs.resample_factor(1000) == 1  # 12.4 across
    assert rs.resample_factor(100) == 2  # 5.76 across
    assert rs.resample_factor(1) == 9  # 1.24 across
    for n in (1, 7, 64, 200, 523):
        k = rs.resample_factor(n)
        assert (6.0 * n / math.pi) ** (1 / 3) * k >= 10.0 * (1 - 1e-12)
    with pytest.raises(ValueError, match="n_voxels"):
        rs.resample_factor(0)


def test_a_resampled_piece_keeps_its_mass_exactly_and_stays_on_its_own_voxels():
    parent = _sphere(24)
    h = parent.voxel_size
    grain, labels = _cap(parent, 2.5 * h)
    piece, lo = _crop(labels, 2)
    n = int(piece.sum())
    k = rs.resample_factor(n)
    assert k >= 2
    mass = parent.density * n * h**3
    p = rs.resample_piece(parent, piece, grain.origin + h * lo, factor=k, mass=mass)
    assert p.mass == mass  # exactly the parent's voxels' mass
    assert p.voxel_size == pytest.approx(h / k, rel=1e-15)
    assert p.equivalent_diameter / p.voxel_size >= 0.9 * rs.RESAMPLE_VOXELS  # the smooth surface trims a little
    # every fine voxel lies in one of the piece's own coarse voxels (no overlap with a sibling) ...
    coarse = np.rint((p.voxel_centres("grid") - grain.origin) / h).astype(int)
    assert np.all(labels[tuple(coarse.T)] == 2)
    # ... and inside the parent's smooth surface (none with a neighbour)
    d, _ = fld.trilinear(parent.field, parent.field_origin, h, p.voxel_centres("grid"))
    assert np.all(d > 0.0)


def test_make_fragments_resamples_the_small_piece_with_exact_mass_and_momentum():
    parent = _sphere(24)
    h = parent.voxel_size
    grain, labels = _cap(parent, 2.5 * h)
    rng = np.random.default_rng(4)
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    rot *= np.linalg.det(rot)
    pos, vel, angvel = rng.normal(size=3) * 1e-3, rng.normal(size=3), rng.normal(size=3) * 1e3
    frags = fg.make_fragments(parent, grain, labels, pos=pos, rot=rot, vel=vel, angvel=angvel, strength=45e6,
                              weibull_m=3.0, resample_voxels=10.0)
    assert len(frags) == 2
    big, small = sorted(frags, key=lambda f: -f.mass)
    assert big.particle.voxel_size == h and small.particle.voxel_size < h
    masses = np.array([f.mass for f in frags])
    assert masses.sum() == pytest.approx(parent.mass, rel=1e-12)
    momentum = sum(f.mass * f.vel for f in frags)
    np.testing.assert_allclose(momentum, parent.mass * vel, rtol=0, atol=1e-12 * parent.mass * np.linalg.norm(vel))
    # no node of one inside the other (what separate_siblings guarantees, to 1e-3 of the finer voxel)
    for a, b in ((big, small), (small, big)):
        world = a.pos + a.particle.nodes @ a.rot.T
        body_b = (world - b.pos) @ b.rot
        d, _ = fld.trilinear(b.particle.field, b.particle.field_origin, b.particle.voxel_size,
                             b.particle.body_to_grid(body_b))
        assert np.all(d <= 1.1e-3 * b.particle.voxel_size)
    # a re-sampled piece is stronger as its size says (Eq. 16)
    d_ratio = small.particle.equivalent_diameter / parent.equivalent_diameter
    assert small.strength == pytest.approx(45e6 * d_ratio**-1.0, rel=1e-12)


def test_a_resampling_beyond_the_memory_left_is_refused_with_the_estimate():
    parent = _sphere(24)
    grain, labels = _cap(parent, 2.5 * parent.voxel_size)
    piece, lo = _crop(labels, 2)
    need = rs.resample_bytes(piece.shape, 4, smoothing=parent.smoothing)
    with pytest.raises(rs.ResampleTooLarge, match="GB"):
        rs.resample_piece(parent, piece, grain.origin + parent.voxel_size * lo, factor=4, mass=1e-9,
                          available=(need - 1, "test limit"))


def _wall_force(particle, depth):
    """Normal force (N) and critical step (s) of ``particle`` pressed ``depth`` (m) onto a wall, its dome (grid +z) down."""
    model = ContactModel(ContactParams(kn=7e6, mu=0.4, stiffness="per_area"))
    model.add_body(0, particle)
    model.add_wall(1, (0.0, 0.0, 1.0))
    rot = np.diag([1.0, -1.0, -1.0]) @ particle.axes  # body → grid → world with grid +z turned down
    z = (particle.nodes @ rot.T)[:, 2]
    pos = np.array([[0.0, 0.0, -z.min() - depth]])
    res = model.compute(model.ids, pos, matrix_to_quat(rot)[None], np.zeros((1, 3)), np.zeros((1, 3)),
                        np.zeros((1, 3)), np.zeros((1, 3)), 1e-9, want_details=True)
    return float(res.force[0, 2]), float(res.dt_critical)


def test_resampled_piece_against_the_same_piece_imaged_finer():
    """The top 2 voxels of a 0.75 mm sphere imaged at 24 voxels (a cap cut at a voxel face), re-sampled 2× finer,
    against the same cap of the same sphere imaged directly at 48 voxels.

    What re-sampling can and cannot do: the re-sampled piece has its parent's surface (the
    24-voxel sphere's smooth field, which lies about a quarter of a coarse voxel inside the
    true sphere), resolved at the fine voxel; the directly imaged one has the 48-voxel
    sphere's. Measured (this commit): volume 0.85 of the direct one; wall force at an
    overlap of 0.1 and 0.3 coarse voxel 0.69 and 0.76 of the direct one, and 0.97 and 0.87 of
    the piece left at the parent's voxels (the surface is the parent's either way); the
    two-point load that meets the Tresca criterion 0.89 of the direct one. Tolerances:
    volume and criterion load within 25 %, contact force within 35 % of the direct image
    and within 15 % of the coarse piece.
    """
    coarse = _sphere(24)
    h = coarse.voxel_size
    grain, labels = _cap(coarse, 2.0 * h)
    piece, lo = _crop(labels, 2)
    n = int(piece.sum())
    re = rs.resample_piece(coarse, piece, grain.origin + h * lo, factor=2, mass=coarse.density * n * h**3)
    at_parent = ImageParticle.from_mask(piece, h, density=RHO, node_spacing=h, origin=grain.origin + h * lo,
                                        parent=coarse)
    g2, lab2 = _cap(_sphere(48), 2.0 * h)
    p2, _ = _crop(lab2, 2)
    direct = ImageParticle.from_mask(p2, h / 2, density=RHO, node_spacing=h)
    assert re.volume == pytest.approx(direct.volume, rel=0.25)
    for depth in (0.1 * h, 0.3 * h):
        f_re, f_di, f_co = (_wall_force(p, depth)[0] for p in (re, direct, at_parent))
        assert f_re == pytest.approx(f_di, rel=0.35), depth
        assert f_re == pytest.approx(f_co, rel=0.15), depth
    # first fracture: two opposite loads across the cap's width; sigma_T = F L / (2 V) reaches sigma_B at F_crit
    f_crit = [2.0 * 45e6 * p.volume / np.ptp(p.nodes, axis=0).max() for p in (re, direct)]
    assert f_crit[0] == pytest.approx(f_crit[1], rel=0.25)


def test_a_crushing_run_with_resampling_keeps_mass_and_momentum_and_has_finer_bodies():
    """A 0.75 mm sphere at 24 voxels crushed (2 m/s) with ``resample_voxels`` = 10 until a fragment is re-sampled: grains +
    fines = the initial mass to 1e-12 after every check; a re-sampled body exists and is >= 9 of its voxels across."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_size_effect import touching

    from idem_yade import runner as sim
    from idem_yade.experiments.setups import SingleSphereSetup
    from idem_yade.hosts.standalone import StandaloneHost

    setup = SingleSphereSetup(grain_voxels=24, strength=45e6, resample_voxels=10.0, check_every=50)
    scene = setup.build()
    touching(scene)
    host = StandaloneHost(scene)
    h0 = next(iter(scene.bodies.values())).particle.voxel_size
    run = sim.Simulation(host, 100000, config=sim.breakage_config(setup), check_every=50, output_every=10**9)
    finer = []
    while host.step < 100000 and not finer:
        run.run_for(1000)
        assert abs(run.mass_balance()) <= 1e-12
        finer = [p for p in host.particles().values() if p.voxel_size < h0]
    assert finer, "no fragment was re-sampled"
    for p in finer:
        assert p.equivalent_diameter / p.voxel_size >= 9.0
