"""The engines' entry point: splitting, Fig. 6 fragmentation, chipping, conservation, edge cases."""

import math

import numpy as np
import pytest

from idem_yade.breakage import breaker as bk
from idem_yade.breakage import fracture as fr
from idem_yade.breakage import fragment as fg
from idem_yade.mechanics.contact import ContactModel, ContactParams, spot_link_distance
from idem_yade.particles import grains
from idem_yade.particles.frames import matrix_to_quat
from idem_yade.particles.particle import ImageParticle
from idem_yade.results import fracture_demo

H = 1e-5
RHO = 2650.0


def _rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


class Placed:
    """A particle with a world pose; converts the mask's index frame to the world."""

    def __init__(self, mask, *, grid_to_world=None, pos=None, **kw):
        self.p = ImageParticle.from_mask(mask, H, density=RHO, **kw)
        self.g2w = np.eye(3) if grid_to_world is None else grid_to_world  # grid → world rotation
        self.pos = np.zeros(3) if pos is None else np.asarray(pos, dtype=np.float64)
        self.rot = self.g2w @ self.p.axes  # body → world

    def world(self, index_points):
        """Points given in the input mask's voxel indices → world, m."""
        g = H * np.asarray(index_points, dtype=np.float64)
        return self.pos + (g - self.p.centroid) @ self.g2w.T

    def vec(self, v):
        return np.asarray(v, dtype=np.float64) @ self.g2w.T

    def brk(self, points_idx, forces, *, vel=(0, 0, 0), angvel=(0, 0, 0), strength=1e-3, radii=None, **cfg):
        return bk.break_particle(
            self.p,
            pos=self.pos,
            rot=self.rot,
            vel=np.asarray(vel, dtype=np.float64),
            angvel=np.asarray(angvel, dtype=np.float64),
            patch_points=self.world(points_idx),
            patch_forces=self.vec(forces),
            patch_radii=radii,
            strength=strength,
            config=bk.BreakageConfig(**cfg),
        )


def _plane_fit(points):
    m = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - m)
    return m, vt[2]


@pytest.mark.parametrize("d", [41, 44])
def test_sphere_loaded_at_two_poles_splits_in_two_equal_halves_along_a_plane(d):
    rng = np.random.default_rng(d)
    sp = Placed(grains.sphere(d), grid_to_world=_rotation(rng), pos=[1e-3, -2e-3, 3e-3])
    c = (d - 1) / 2.0
    poles = [(c, c, c + d / 2), (c, c, c - d / 2)]
    F = 40.0
    res = sp.brk(poles, [(0, 0, -F), (0, 0, F)], strength=1e6)
    assert res.broken, res.reason
    assert res.mechanism == "splitting"
    assert len(res.fragments) == 2
    m = sorted(f.mass for f in res.fragments)
    assert (m[1] - m[0]) / (m[1] + m[0]) <= 0.02  # two equal halves within 2 %
    # σ by Eq. 10 is the closed form, in the world frame
    R = 0.5 * d * H
    n = sp.vec([0, 0, 1.0])
    assert n @ res.stresses.tensor @ n == pytest.approx(-2 * F * R / sp.p.volume, rel=1e-9)
    # the sheet is a plane through both poles within a voxel and a half (1.42 voxels at d = 44 on
    # one CPU, under 1 on another: the height field's relaxation ends where the last bits lead it)
    sheet = res.sheets[0]
    x = res.to_world(sheet.surface()[sheet.inside])
    mid, normal = _plane_fit(x)
    assert np.abs((x - mid) @ normal).max() <= 1.5 * H
    assert np.abs((sp.world(poles) - mid) @ normal).max() <= H
    # and the path between them runs along the axis within a voxel
    pp = res.path_points[0] - sp.world([(c, c, c)])[0]
    assert np.linalg.norm(pp - np.outer(pp @ n, n), axis=1).max() <= H


def _notched_block():
    m = np.ones((48, 16, 36), dtype=bool)
    m[23:25, :, 22:] = False  # a slot from the top ...
    m[19:29, :, 18:22] = False  # ... ending in a wider keyhole
    return m


def test_three_loads_whose_sheets_cross_give_five_fragments_fig6():
    # the set operations and the labelling of Fig. 6 (Eq. 15), on sheets that cross as the
    # paper draws them: straight, so with the uniform cost (the stress cost bends them
    # so that they cross below the keyhole and the two horns join: four pieces)
    blk = Placed(_notched_block())
    pts = [(23.5, 7.5, 17.5), (6, 7.5, -0.5), (41, 7.5, -0.5)]  # keyhole floor, two bottom supports
    stress = blk.brk(pts, [(0, 0, -2.0), (0, 0, 1.0), (0, 0, 1.0)])
    assert stress.mechanism == "fragmentation" and len(stress.fragments) >= 3
    assert sum(f.n_voxels for f in stress.fragments) == blk.p.n_voxels
    res = blk.brk(pts, [(0, 0, -2.0), (0, 0, 1.0), (0, 0, 1.0)], cost="uniform")
    assert res.broken, res.reason
    assert res.couples == ((0, 1), (0, 2))
    assert len(res.sheets) == 2
    assert res.mechanism == "fragmentation"
    assert len(res.fragments) == 5
    # the set operations give four codes; one of them is two separate pieces
    codes = []
    for f in res.fragments:
        vox = f.particle.voxel_centres("grid")
        codes.append(np.unique(fg.sheet_codes(vox, res.sheets)))
    assert all(c.size == 1 for c in codes)
    counts = np.bincount(np.concatenate(codes), minlength=4)
    assert sorted(counts.tolist()) == [1, 1, 1, 2]
    # ... the two horns beside the notch, above both sheets
    twins = [f for f, c in zip(res.fragments, codes) if counts[c[0]] == 2]
    xs = sorted(f.particle.centroid[0] / H for f in twins)
    assert xs[0] < 23.5 < xs[1]
    assert sum(f.n_voxels for f in res.fragments) == blk.p.n_voxels


def _angular_block():
    """A cube cut by five planes (an angular grain), keeping the edge x = z = 39 intact."""
    i, j, k = np.indices((40, 40, 40)).astype(np.float64)
    m = np.ones((40, 40, 40), dtype=bool)
    m &= i + j + k >= 22  # corner cuts
    m &= -i + j + k <= 62
    m &= i - j + 0.5 * k <= 48
    m &= 0.4 * i + j - k <= 30
    m &= j - 0.2 * i >= -2
    return m


def test_a_load_pair_close_to_an_edge_chips_off_a_small_piece():
    blk = Placed(_angular_block(), grid_to_world=_rotation(np.random.default_rng(9)))
    assert blk.p.mask.sum() < 40**3  # really cut
    pts = [(33, 20, 39.5), (39.5, 20, 33)]  # on the two faces of the edge x = z = 39, 6 voxels in
    res = blk.brk(pts, [(0, 0, -1.0), (-1.0, 0, 0)])
    assert res.broken, res.reason
    assert res.mechanism == "chipping"
    small = min(res.fragments, key=lambda f: f.mass)
    assert small.mass < 0.2 * blk.p.mass
    # the chip is the edge: at the loads' section it ends at the chord AB (4.24 voxels in
    # from the edge line x = z = 39; the grain is 40 voxels across) and it holds the edge
    # there; away from the loads the stress pulls the sheet in, toward the loads' lines
    v = small.particle.voxel_centres("grid") / H
    depth = (39 + 39 - v[:, 0] - v[:, 2]) / math.sqrt(2)  # distance in from the edge, voxels
    at_loads = v[:, 1] == 20
    assert depth[at_loads].max() <= 6 / math.sqrt(2) + 1.0
    assert depth[at_loads].min() <= 1.0
    assert np.ptp(v[:, 1]) >= 30  # along (most of) the edge


def test_conservation_and_placement_through_the_entry_point():
    rng = np.random.default_rng(4)
    sp = Placed(grains.angular_grain(36, seed=2), grid_to_world=_rotation(rng), pos=[2e-3, 1e-3, -1e-3])
    idx = np.argwhere(sp.p.mask) + 0.0  # p.mask index = input index + offset; use the grid
    grid_pts = sp.p.field_origin + H * idx
    top = grid_pts[np.argmax(grid_pts @ [0.2, 0.1, 1.0])] / H
    bot = grid_pts[np.argmax(grid_pts @ [-0.1, 0.3, -1.0])] / H
    vel = np.array([0.5, -0.2, 0.1])
    angvel = np.array([100.0, 30.0, -60.0])
    res = sp.brk([top, bot], [(0.1, 0, -1.0), (-0.1, 0, 1.0)], vel=vel, angvel=angvel)
    assert res.broken, res.reason
    frags = res.fragments
    assert sum(f.n_voxels for f in frags) == sp.p.n_voxels
    mass = sum(f.mass for f in frags)
    assert abs(mass - sp.p.mass) <= 1e-12 * sp.p.mass
    mom = sum(f.mass * f.vel for f in frags)
    assert np.linalg.norm(mom - sp.p.mass * vel) <= 1e-12 * sp.p.mass * np.linalg.norm(vel)
    centre = sum(f.mass * f.pos for f in frags) / mass
    np.testing.assert_allclose(centre, sp.pos, rtol=0, atol=1e-9 * H)
    for f in frags:
        np.testing.assert_allclose(f.vel, vel + np.cross(angvel, f.pos - sp.pos), rtol=1e-12)
        # the fragment's centroid is where its voxels were in the parent, in the world
        world_vox = res.to_world(f.particle.voxel_centres("grid"))
        np.testing.assert_allclose(f.pos, world_vox.mean(axis=0), rtol=0, atol=1e-9 * H)
        want = 1e-3 * (f.particle.equivalent_diameter / sp.p.equivalent_diameter) ** -1.0
        assert f.strength == pytest.approx(want, rel=1e-12)
    assert set(res.timings) >= set(bk.STAGES)
    ev = res.event(step=120, time=1.2e-7, parent=7, fragment_ids=range(10, 10 + len(frags)))
    assert ev["parent"] == 7 and len(ev["fragments"]) == len(frags) == len(ev["masses"])
    assert ev["mechanism"] == res.mechanism and ev["sigma_T"] == res.stresses.tresca


# --------------------------------------------------------------------------- edge cases


@pytest.fixture(scope="module")
def sphere30():
    return Placed(grains.sphere(30))


def _unchanged(res, placed, before):
    assert not res.broken
    assert res.fragments == ()
    assert res.mechanism == "none"
    for name, arr in before.items():
        np.testing.assert_array_equal(getattr(placed.p, name), arr)


def _snapshot(placed):
    return {n: np.array(getattr(placed.p, n)) for n in ("mask", "field", "centroid", "axes", "nodes")}


def test_below_criterion_fewer_than_two_contacts_and_coincident_points(sphere30):
    sp = sphere30
    before = _snapshot(sp)
    poles = [(14.5, 14.5, 29.5), (14.5, 14.5, -0.5)]
    res = sp.brk(poles, [(0, 0, -1.0), (0, 0, 1.0)], strength=1e12)
    _unchanged(res, sp, before)
    assert res.reason.startswith("stress below criterion 'both'")
    assert "σ_B=1e+12 Pa" in res.reason
    # one loaded contact (the other has zero force), stress still above the criterion
    res = sp.brk(poles, [(0, 0, -1.0), (0, 0, 0.0)])
    _unchanged(res, sp, before)
    assert res.reason.startswith("fewer than two contacts")
    # two contacts at (almost) the same point
    res = sp.brk([poles[0], (14.6, 14.5, 29.5)], [(0, 0, -1.0), (0.1, 0, -1.0)])
    _unchanged(res, sp, before)
    assert res.reason.startswith("contact points coincide")


def _rigid_ke(mass, inertia_world, v, w):
    return 0.5 * mass * float(v @ v) + 0.5 * float(w @ inertia_world @ w)


def _world_inertia(placed_or_frag_particle, rot):
    return rot @ np.diag(placed_or_frag_particle.inertia) @ rot.T


def test_a_grain_of_a_few_voxels_is_comminuted_and_the_voxel_floor_is_reported():
    """65 voxels < 2 × the 64-voxel floor (0.5 % of the grain is less than a voxel): all fines."""
    tiny = Placed(grains.sphere(5))
    before = _snapshot(tiny)
    v, w = np.array([0.3, -0.1, 0.2]), np.array([50.0, -20.0, 10.0])
    res = tiny.brk([(2, 2, 4.5), (2, 2, -0.5)], [(0, 0, -1.0), (0, 0, 1.0)], vel=v, angvel=w)
    assert res.broken and res.mechanism == "comminution" and res.fragments == ()
    assert res.reason.startswith("comminuted")
    assert res.minimum.limit == "voxels" and res.minimum.floor_binds and "voxel floor" in res.reason
    assert res.minimum.voxels == 64
    f = res.fines
    assert f.n_voxels == tiny.p.n_voxels and f.mass == tiny.p.mass and f.volume == tiny.p.volume
    np.testing.assert_allclose(f.momentum, tiny.p.mass * v, rtol=1e-12)
    ke = _rigid_ke(tiny.p.mass, _world_inertia(tiny.p, tiny.rot), v, w)
    assert f.kinetic_energy == pytest.approx(ke, rel=1e-12)
    for name, arr in before.items():  # the particle itself is not changed
        np.testing.assert_array_equal(getattr(tiny.p, name), arr)
    ev = res.event(step=1, time=1e-9, parent=3)
    assert ev["fragments"] == () and ev["fines_mass"] == tiny.p.mass and ev["min_fragment_limit"] == "voxels"


def test_a_grain_below_twice_the_physical_minimum_is_comminuted(sphere30):
    """The minimum as a length, or as a fraction of the original grain: the grain cannot be
    cut into two pieces above it, so it is fines (no fracture is computed)."""
    sp = sphere30
    poles = [(14.5, 14.5, 29.5), (14.5, 14.5, -0.5)]
    d = sp.p.equivalent_diameter
    res = sp.brk(poles, [(0, 0, -1.0), (0, 0, 1.0)], min_fragment_size=0.8 * d)  # V_min = 0.512 V
    assert res.mechanism == "comminution" and res.minimum.limit == "size" and res.sheets == ()
    assert res.minimum.volume == pytest.approx(0.512 * sp.p.volume, rel=1e-12)
    assert res.fines.mass == sp.p.mass
    # as a fraction of its original grain (ten times its volume): 6 % of that is 0.6 V
    res = bk.break_particle(sp.p, pos=sp.pos, rot=sp.rot, vel=np.zeros(3), angvel=np.zeros(3),
                            patch_points=sp.world(poles), patch_forces=[(0, 0, -1.0), (0, 0, 1.0)], strength=1e-3,
                            original_volume=10 * sp.p.volume, config=bk.BreakageConfig(min_fragment_fraction=0.06))
    assert res.mechanism == "comminution" and res.minimum.limit == "fraction"
    # 4 % of it (0.4 V): the halves are above the minimum, it splits
    res = bk.break_particle(sp.p, pos=sp.pos, rot=sp.rot, vel=np.zeros(3), angvel=np.zeros(3),
                            patch_points=sp.world(poles), patch_forces=[(0, 0, -1.0), (0, 0, 1.0)], strength=1e-3,
                            original_volume=10 * sp.p.volume, config=bk.BreakageConfig(min_fragment_fraction=0.04))
    assert res.mechanism == "splitting" and res.fines is None and len(res.fragments) == 2


def test_a_sheet_that_leaves_one_side_empty_does_not_break():
    # two contacts on the bottom face pinch it along its length; with one plane angle
    # (normal e1 × p = axis 2, the face normal) and a prohibitive bending penalty the
    # sheet is the face itself: everything lies on one side
    box = Placed(np.ones((30, 20, 20), dtype=bool))
    before = _snapshot(box)
    res = box.brk([(5, 10, -0.5), (25, 10, -0.5)], [(1.0, 0, 0), (-1.0, 0, 0)], n_angles=1, flatness_penalty=1.0)
    _unchanged(res, box, before)
    assert res.reason.startswith("sheet does not separate the grain")
    assert len(res.sheets) == 1 and len(res.paths) == 1  # the attempt is reported


def test_a_chip_below_the_minimum_leaves_as_fines_and_the_rest_stays_a_grain():
    """The edge chip of the angular block (< 20 % of it) is below a 20 % minimum: the block
    stays one grain, the chip is fines; voxels, mass, momentum and kinetic energy add up."""
    blk = Placed(_angular_block(), grid_to_world=_rotation(np.random.default_rng(9)))
    pts = [(33, 20, 39.5), (39.5, 20, 33)]
    v, w = np.array([0.2, 0.1, -0.3]), np.array([-40.0, 25.0, 60.0])
    res = blk.brk(pts, [(0, 0, -1.0), (-1.0, 0, 0)], vel=v, angvel=w, min_fragment_fraction=0.2)
    assert res.broken and res.mechanism == "chipping" and len(res.fragments) == 1
    (f,) = res.fragments
    fines = res.fines
    assert res.minimum.limit == "fraction" and res.minimum.voxels == math.ceil(0.2 * blk.p.n_voxels)
    assert 0 < fines.n_voxels < 0.2 * blk.p.n_voxels
    assert f.n_voxels + fines.n_voxels == blk.p.n_voxels
    assert abs(f.mass + fines.mass - blk.p.mass) <= 1e-12 * blk.p.mass
    np.testing.assert_allclose(f.mass * f.vel + fines.momentum, blk.p.mass * v, rtol=1e-12)
    ke_parent = _rigid_ke(blk.p.mass, _world_inertia(blk.p, blk.rot), v, w)
    ke_frag = _rigid_ke(f.mass, _world_inertia(f.particle, f.rot), f.vel, f.angvel)
    assert ke_frag + fines.kinetic_energy == pytest.approx(ke_parent, rel=1e-9)
    # the fines' centroid is the chip's: near the loaded edge, away from the kept piece
    edge = blk.world([(39, 20, 39)])[0]
    assert np.linalg.norm(fines.centroid - edge) < np.linalg.norm(f.pos - edge)
    # with the default minimum (0.5 %) the same chip is a grain
    res = blk.brk(pts, [(0, 0, -1.0), (-1.0, 0, 0)])
    assert res.mechanism == "chipping" and len(res.fragments) == 2 and res.fines is None


def test_check_criterion_is_the_cheap_part_of_break_particle(sphere30):
    sp = sphere30
    poles = sp.world([(14.5, 14.5, 29.5), (14.5, 14.5, -0.5)])
    forces = sp.vec([(0, 0, -1.0), (0, 0, 1.0)])
    chk = bk.check_criterion(sp.p, pos=sp.pos, points=poles, forces=forces, strength=1e3)
    assert chk.failed and chk.reason == "criterion met"
    res = bk.break_particle(
        sp.p, pos=sp.pos, rot=sp.rot, vel=np.zeros(3), angvel=np.zeros(3),
        patch_points=poles, patch_forces=forces, strength=1e3,
    )
    np.testing.assert_allclose(res.stresses.tensor, chk.stresses.tensor, rtol=1e-12)
    chk = bk.check_criterion(sp.p, pos=sp.pos, points=poles, forces=forces, strength=1e12)
    assert not chk.failed and chk.reason.startswith("stress below criterion")
    # node forces, when given, are what Eq. 10 uses (here: four nodes, twice the load)
    nodes = np.repeat(poles, 2, axis=0)
    res2 = bk.break_particle(
        sp.p, pos=sp.pos, rot=sp.rot, vel=np.zeros(3), angvel=np.zeros(3),
        patch_points=poles, patch_forces=forces, node_points=nodes, node_forces=np.repeat(forces, 2, axis=0),
        strength=1e12,
    )
    np.testing.assert_allclose(res2.stresses.tensor, 2 * chk.stresses.tensor, rtol=1e-12)


def test_config_checks_and_initial_strengths():
    cfg = bk.BreakageConfig()
    assert cfg.criterion == "both" and cfg.strength == 100e6 and cfg.weibull_m == 3.0
    np.testing.assert_array_equal(cfg.initial_strengths(3), [100e6] * 3)
    rnd = bk.BreakageConfig(random_strength=True, seed=5)
    a, b = rnd.initial_strengths(100), rnd.initial_strengths(100)
    np.testing.assert_array_equal(a, b)
    assert a.std() > 0 and np.all(a > 0)
    for bad in (
        dict(criterion="max"),
        dict(strength=-1.0),
        dict(weibull_m=0.0),
        dict(coupling_fraction=1.5),
        dict(min_fragment_voxels=0),
        dict(n_angles=0),
        dict(sheet_smoothing=-1.0),
        dict(sheet_smoothing=1.0),  # a fraction of the grain, not voxels
        dict(epsilon=0.0),
        dict(cost="linear"),
        dict(field_loads="some"),
        dict(cost_percentiles=(99.0, 1.0)),
    ):
        with pytest.raises(ValueError):
            bk.BreakageConfig(**bad)
    with pytest.raises(Exception):
        cfg.strength = 1.0  # frozen


def test_entry_point_input_errors(sphere30):
    sp = sphere30
    kw = dict(pos=np.zeros(3), vel=np.zeros(3), angvel=np.zeros(3), patch_points=np.zeros((2, 3)),
              patch_forces=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="proper rotation"):
        bk.break_particle(sp.p, rot=2 * np.eye(3), **kw)
    with pytest.raises(ValueError, match="proper rotation"):
        bk.break_particle(sp.p, rot=-np.eye(3), **kw)
    kw["patch_forces"] = np.zeros((3, 3))
    with pytest.raises(ValueError, match="patch_forces must have the shape"):
        bk.break_particle(sp.p, rot=np.eye(3), **kw)
    kw["patch_forces"] = np.zeros((2, 3))
    kw["pos"] = np.zeros(2)
    with pytest.raises(ValueError, match="pos must be a finite 3-vector"):
        bk.break_particle(sp.p, rot=np.eye(3), **kw)
    poles = [(14.5, 14.5, 29.5), (14.5, 14.5, -0.5)]
    for bad in ([H, -H], [H, H, H], [H, np.nan]):
        with pytest.raises(ValueError, match="patch_radii"):
            sp.brk(poles, [(0, 0, -1.0), (0, 0, 1.0)], radii=bad)
    assert math.isfinite(fr.GrainVoxels.from_particle(sp.p).voxel_size)


# --------------------------------------------------------------------------- loads and spots


def test_patch_radii_clip_the_field_and_a_voxel_is_the_floor(sphere30):
    sp = sphere30
    poles = [(14.5, 14.5, 29.5), (14.5, 14.5, -0.5)]
    forces = [(0, 0, -1.0), (0, 0, 1.0)]
    res = sp.brk(poles, forces)
    np.testing.assert_allclose(res.loads.radii, H)  # default: one voxel
    assert not res.loads.floor_bound.any()
    res = sp.brk(poles, forces, radii=[3 * H, 0.2 * H])
    np.testing.assert_allclose(res.loads.radii, [3 * H, H])
    np.testing.assert_array_equal(res.loads.floor_bound, [False, True])
    res = sp.brk(poles, forces, radii=2 * H)  # one radius for all
    np.testing.assert_allclose(res.loads.radii, 2 * H)


def test_patch_radius_of_a_sphere_on_a_wall_is_its_contact_circle():
    # a sphere of radius R pressed δ into a plane touches it on a disc of radius √(2Rδ)
    d, h = 40, H
    p = ImageParticle.from_mask(grains.sphere(d), h, density=RHO)
    model = ContactModel(ContactParams())
    model.add_body(1, p)
    model.add_wall(2, (0.0, 0.0, 1.0))
    delta = 1.0 * h
    pos = np.array([[0.0, 0.0, -p.nodes[:, 2].min() - delta]])
    z = np.zeros((1, 3))
    res = model.compute(model.ids, pos, np.array([[1.0, 0, 0, 0]]), z, z, z, z, 1e-9, want_details=True)
    patch = res.patches(1, link_distance=spot_link_distance(p.node_spacing))
    assert patch.n == 1 and patch.n_nodes[0] >= 20
    assert patch.radius[0] == pytest.approx(math.sqrt(2 * 0.5 * d * h * delta), rel=0.15)
    whole = res.patches(1)
    np.testing.assert_allclose(whole.radius, patch.radius, rtol=1e-12)  # one spot: the same patch


def _u_grain():
    m = np.zeros((40, 16, 24), dtype=bool)
    m[:, :, 8:] = True  # the bar
    m[:10, :, :8] = True  # its legs
    m[30:, :, :8] = True
    return m


def test_a_grain_touching_a_neighbour_at_two_spots_gets_two_loads_inside_it():
    # a U standing on a wall: one neighbour, two spots of contact under its legs
    p = ImageParticle.from_mask(_u_grain(), H, density=RHO)
    quat = matrix_to_quat(p.axes)  # body → world = body → grid: the world is the grid about the centroid
    pos = np.array([[0.0, 0.0, -(p.nodes @ p.axes.T)[:, 2].min() - 0.3 * H]])
    model = ContactModel(ContactParams())
    model.add_body(1, p)
    model.add_wall(2, (0.0, 0.0, 1.0))
    z = np.zeros((1, 3))
    res = model.compute(model.ids, pos, quat[None], z, z, z, z, 1e-9, want_details=True)
    whole = res.patches(1)
    spots = res.patches(1, link_distance=spot_link_distance(p.node_spacing))
    assert whole.n == 1 and spots.n == 2
    assert np.all(spots.other == 2) and spots.is_wall.all()
    np.testing.assert_allclose(spots.force.sum(axis=0), whole.force[0], rtol=1e-12)
    assert spots.n_nodes.sum() == whole.n_nodes[0]
    grain = fr.GrainVoxels.from_particle(p)
    to_grid = lambda x: x - pos[0] + p.centroid  # noqa: E731
    # the one-patch point lies under the gap, outside the grain; each spot's is under a leg
    assert not grain.contains(to_grid(whole.point))[0]
    legs = to_grid(spots.point)[:, 0] / H - p.field_origin[0] / H
    assert sorted(np.round(legs).tolist()) == pytest.approx([p.pad + 4.5, p.pad + 34.5], abs=1.5)
    # through break_particle: with a load on the bar's top, three loads, each inside
    top = np.array([[0.0, 0.0, (p.nodes @ p.axes.T)[:, 2].max()]]) + pos
    f_top = -spots.force.sum(axis=0, keepdims=True)
    brk = bk.break_particle(
        p, pos=pos[0], rot=p.axes.copy(), vel=np.zeros(3), angvel=np.zeros(3),
        patch_points=np.r_[top, spots.point], patch_forces=np.r_[f_top, spots.force],
        patch_radii=np.r_[0.0, spots.radius], strength=1e-3,
    )
    assert brk.loads.n == 3
    assert np.all(grain.contains(brk.loads.points))
    assert brk.loads.moved.max() < 1.5 * H
    assert brk.broken, brk.reason


# --------------------------------------------------------------------------- what the stress does


def _sphere_with_lateral(d, lateral):
    """A sphere with polar loads ±1 N along grid z and a lateral load at +y pushing −y."""
    sp = Placed(grains.sphere(d))
    c = (d - 1) / 2.0
    pts = [(c, c, c + d / 2), (c, c, c - d / 2), (c, c + d / 2, c)]
    forces = [(0, 0, -1.0), (0, 0, 1.0), (0, -lateral, 0)]
    return sp, pts, forces


def test_a_lateral_load_moves_the_path_and_the_sheet_toward_it():
    # the polar couple's sheet with its orientation pinned (one angle: normal along y,
    # toward the lateral load), against the uniform cost's, which the lateral load does
    # not touch; coupling 0.7 keeps every lateral load out of the couples
    sp, pts, forces = _sphere_with_lateral(32, 0.0)
    y0 = sp.world([((32 - 1) / 2.0,) * 3])[0, 1]

    def towards(res):
        x = res.to_world(res.sheets[0].surface()[res.sheets[0].inside])
        return (x[:, 1].mean() - y0) / H, (res.path_points[0][:, 1] - y0) / H

    ref, _ = towards(sp.brk(pts, forces, n_angles=1, coupling_fraction=0.7, cost="uniform"))
    moves, path_moves = [], []
    for lateral in (0.0, 0.25, 0.45, 0.65):
        sp, pts, forces = _sphere_with_lateral(32, lateral)
        res = sp.brk(pts, forces, n_angles=1, coupling_fraction=0.7)
        assert res.couples == ((0, 1),) and res.field_members == (((0, 1, 2),) if lateral else ((0, 1),))
        assert np.allclose(res.sheets[0].frame[:, 2], [0, -1, 0])
        sheet_y, path_y = towards(res)
        moves.append(sheet_y - ref)
        path_moves.append(path_y.max())
    assert abs(moves[0]) < 0.25  # no lateral load: where the uniform cost puts it
    assert moves[2] > 1.0  # 45 % of the polar load: more than a voxel toward it
    assert np.all(np.diff(moves) > 0.0)  # and more with more load
    assert path_moves[0] == pytest.approx(0.0, abs=0.1)
    assert path_moves[2] > 0.5 and np.all(np.diff(path_moves) > 0.0)


def test_three_oblique_loads_give_non_planar_sheets_and_the_uniform_cost_planes():
    p, res, _, _ = fracture_demo.demo_breakage(size=48)
    _, uni, _, _ = fracture_demo.demo_breakage(particle=p, cost="uniform")
    assert len(res.sheets) == len(uni.sheets) == 2
    h = p.voxel_size
    for s, u in zip(res.sheets, uni.sheets):
        assert s.plane_deviation() >= 1.5 * h  # 3 % of the 48-voxel diameter
        assert u.plane_deviation() <= 0.5 * h


def _iou_against(fine, coarse):
    """Each fine fragment's best intersection over union with a coarse one, on the
    voxels of the fine grid inside both grains (nearest-voxel resampling)."""
    pf, rf = fine
    pc, rc = coarse

    def labels(p, res):
        lab = np.zeros(p.mask.shape, dtype=np.int64)
        for k, f in enumerate(res.fragments, start=1):
            idx = np.rint((f.particle.voxel_centres("grid") - p.field_origin) / p.voxel_size).astype(np.int64)
            lab[tuple(idx.T)] = k
        return lab

    lf, lc = labels(pf, rf), labels(pc, rc)
    idx = np.argwhere(lf > 0)
    rel = pf.field_origin + pf.voxel_size * idx - pf.centroid
    ci = np.rint((rel + pc.centroid - pc.field_origin) / pc.voxel_size).astype(np.int64)
    ok = np.all((ci >= 0) & (ci < lc.shape), axis=1)
    coarse_lab = np.zeros(len(ci), dtype=np.int64)
    coarse_lab[ok] = lc[tuple(ci[ok].T)]
    fine_lab = lf[tuple(idx.T)]
    both = coarse_lab > 0
    out = []
    for k in range(1, len(rf.fragments) + 1):
        a = (fine_lab == k) & both
        out.append(max(np.sum(a & (coarse_lab == m) & both) / np.sum(a | ((coarse_lab == m) & both))
                       for m in range(1, len(rc.fragments) + 1)))
    return np.array(out)


def test_the_same_grain_under_the_same_loads_breaks_the_same_at_32_48_and_96_voxels():
    # the demo grain (0.75 mm) imaged at three resolutions, loaded at the same physical
    # points (taken on the finest) with a 30 µm patch radius; pieces under 3 % of the
    # grain join a neighbour at every resolution (a voxel count would be another
    # physical size at each)
    fine = fracture_demo.demo_particle(96)
    pts, _ = fracture_demo.demo_loads(fine)
    runs = {}
    for n in (32, 48, 96):
        p = fine if n == 96 else fracture_demo.demo_particle(n)
        p, res, _, _ = fracture_demo.demo_breakage(particle=p, points=pts)  # pieces < 3 % join (the demo's rule)
        assert res.broken and len(res.fragments) == 3, res.reason
        grain = fr.GrainVoxels.from_particle(p)
        assert np.all(grain.contains(res.loads.points))  # every load inside the grain
        runs[n] = (p, res)
    frac = {n: np.sort([f.n_voxels / p.n_voxels for f in res.fragments]) for n, (p, res) in runs.items()}
    for n in (32, 48):
        assert np.abs(frac[n] - frac[96]).max() <= 0.03
        assert _iou_against(runs[96], runs[n]).min() >= 0.9


def test_the_papers_von_mises_and_tresca_rule_is_the_tresca_condition():
    # σ_T = ½ max |σ_a − σ_b| and σ_v (Eq. 12) satisfy √3 σ_T ≤ σ_v ≤ 2 σ_T, so σ_v > σ_B
    # follows from σ_T > σ_B: "both" decides as "tresca" does, "either" as "von_mises"
    from idem_yade.breakage import stress as st

    rng = np.random.default_rng(11)
    for _ in range(500):
        a = rng.normal(scale=50e6, size=(3, 3))
        state = st.stress_state(np.eye(3), a, np.zeros(3), 1.0)  # σ = sym(a)
        assert math.sqrt(3) * state.tresca <= state.von_mises * (1 + 1e-12)
        assert state.von_mises <= 2 * state.tresca * (1 + 1e-12)
        s = float(rng.uniform(0.2, 1.2) * state.von_mises)
        assert st.criterion_met(state, s, "both") == st.criterion_met(state, s, "tresca")
        assert st.criterion_met(state, s, "either") == st.criterion_met(state, s, "von_mises")
    # the bounds are reached: pure shear (√3) and uniaxial stress (2)
    shear = st.stress_state(np.eye(3), np.diag([1.0, -1.0, 0.0]), np.zeros(3), 1.0)
    uniaxial = st.stress_state(np.eye(3), np.diag([1.0, 0.0, 0.0]), np.zeros(3), 1.0)
    assert shear.von_mises == pytest.approx(math.sqrt(3) * shear.tresca, rel=1e-12)
    assert uniaxial.von_mises == pytest.approx(2 * uniaxial.tresca, rel=1e-12)
