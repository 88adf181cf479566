"""Sheet sides, set intersections (Eq. 15), 26-connected labelling (Fig. 6), merging, new particles."""

import numpy as np
import pytest
from scipy import ndimage

from idem_yade.breakage import fracture as fr
from idem_yade.breakage import fragment as fg
from idem_yade.particles import grains
from idem_yade.particles.particle import ImageParticle

H = 1e-5
STRUCT26 = np.ones((3, 3, 3), dtype=bool)


def _plane_sheet(grain, point, normal):
    """A flat Sheet through a grid-frame point (m) with the given normal."""
    e3 = np.asarray(normal, dtype=np.float64)
    e3 /= np.linalg.norm(e3)
    p, q = fr._perpendicular_basis(e3)
    frame = np.stack([p, q, e3], axis=1)
    if np.linalg.det(frame) < 0:
        frame[:, 1] = -frame[:, 1]
    loc = (grain.points - point) @ frame
    u = np.arange(loc[:, 0].min() - H, loc[:, 0].max() + 2 * H, H)
    v = np.arange(loc[:, 1].min() - H, loc[:, 1].max() + 2 * H, H)
    return fr.Sheet(
        origin=np.asarray(point, dtype=np.float64),
        frame=frame,
        u=u,
        v=v,
        height=np.zeros((u.size, v.size)),
        inside=np.ones((u.size, v.size), dtype=bool),
        angle=0.0,
        mean_cost=0.0,
        spine=np.asarray(point, dtype=np.float64)[None, :],
    )


def _notched_block():
    """A block with a keyhole notch from the top down to (23.5, ·, 17.5) (Fig. 6 set-up)."""
    m = np.ones((48, 16, 36), dtype=bool)
    m[23:25, :, 22:] = False
    m[19:29, :, 18:22] = False
    return m


def test_two_crossing_sheets_give_four_codes_one_in_two_pieces_five_fragments():
    g = fr.GrainVoxels.from_mask(_notched_block(), H)
    apex = np.array([23.5, 7.5, 17.5]) * H
    # two planes through the apex, both containing grid axis 1, towards the bottom corners
    s1 = _plane_sheet(g, apex, [20.0, 0.0, -17.5])
    s2 = _plane_sheet(g, apex, [20.0, 0.0, 17.5])
    codes = fg.sheet_codes(g.points, [s1, s2])
    assert set(np.unique(codes)) == {0, 1, 2, 3}
    labels, piece_code = fg.label_pieces(g.mask, codes)
    assert labels.max() == 5
    assert sorted(np.bincount(piece_code).tolist()) == [1, 1, 1, 2]
    split_code = int(np.flatnonzero(np.bincount(piece_code) == 2)[0])
    # the split code is the wedge above both sheets: the two horns beside the notch
    two = [lab + 1 for lab in np.flatnonzero(piece_code == split_code)]
    xs = [g.to_grid(np.argwhere(labels == lab))[:, 0].mean() / H for lab in two]
    assert min(xs) < 23.5 < max(xs)
    # every voxel has exactly one label
    assert np.array_equal(labels > 0, g.mask)


def test_labelling_agrees_with_scipy_26_connectivity():
    rng = np.random.default_rng(3)
    mask = grains.angular_grain(20, seed=2)
    g = fr.GrainVoxels.from_mask(mask, H)
    codes = rng.integers(0, 3, g.n_voxels)
    labels, piece_code = fg.label_pieces(g.mask, codes)
    box = g.scatter(codes + 1, fill=0).astype(int)
    for c in range(3):
        _, n = ndimage.label(box == c + 1, structure=STRUCT26)
        assert np.count_nonzero(piece_code == c) == n
    # pieces are exactly the connected components: each label is one component,
    # and no two labels of one code touch
    for lab in range(1, labels.max() + 1):
        _, n = ndimage.label(labels == lab, structure=STRUCT26)
        assert n == 1
    # diagonal (corner) contact joins voxels
    tiny = np.zeros((4, 4, 4), dtype=bool)
    tiny[1, 1, 1] = tiny[2, 2, 2] = True
    lab, pc = fg.label_pieces(tiny, np.zeros(2, dtype=int))
    assert lab.max() == 1


def test_tiny_pieces_join_the_neighbour_sharing_most_faces():
    lab = np.zeros((12, 6, 6), dtype=np.int32)
    lab[1:5, 1:5, 1:5] = 1  # 64 voxels
    lab[5:11, 1:5, 1:5] = 2
    lab[5, 1:5, 1:3] = 3  # 8 voxels cut out of piece 2's first layer
    out = fg.merge_small(lab, 10)
    assert out.max() == 2
    assert np.count_nonzero(out) == np.count_nonzero(lab)
    # piece 3 (x = 5, z in 1..2) shares 8 faces with piece 1 (at x = 4) and 8 + 4 with
    # piece 2 (at x = 6, and at z = 3 in its own layer): it joins piece 2
    assert np.all(out[5, 1:5, 1:3] == out[6, 1, 1])
    assert np.count_nonzero(out == out[1, 1, 1]) == 64
    # a piece touching others only by corners joins the one it touches
    lab = np.zeros((8, 8, 8), dtype=np.int32)
    lab[0:4, 0:4, 0:4] = 1
    lab[4, 4, 4] = 2
    out = fg.merge_small(lab, 2)
    assert out.max() == 1 and np.count_nonzero(out) == 65
    # nothing to merge, or a single piece: unchanged
    assert np.array_equal(fg.merge_small(lab, 1), lab)
    one = (lab > 0).astype(np.int32)
    assert np.array_equal(fg.merge_small(one, 1000), one)


def test_mechanism_names():
    assert fg.mechanism([5.0, 5.2], 10.2) == "splitting"
    assert fg.mechanism([7.0, 3.0], 10.0) == "splitting"
    assert fg.mechanism([8.1, 1.9], 10.0) == "chipping"
    assert fg.mechanism([3.0, 3.0, 4.0], 10.0) == "fragmentation"
    assert fg.mechanism([10.0], 10.0) == "none"


def _rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def test_fragments_conserve_voxels_mass_momentum_and_sit_where_the_voxels_were():
    rng = np.random.default_rng(8)
    parent = ImageParticle.from_mask(grains.angular_grain(28, seed=6), H, density=2650.0)
    g = fr.GrainVoxels.from_particle(parent)
    c = g.points.mean(axis=0)
    sheets = [_plane_sheet(g, c, [1.0, 0.3, 0.2]), _plane_sheet(g, c + 3 * H, [0.0, 1.0, -0.4])]
    labels, _ = fg.label_pieces(g.mask, fg.sheet_codes(g.points, sheets))
    labels = fg.merge_small(labels, 20)
    pos = np.array([1e-3, -2e-3, 5e-4])
    rot = _rotation(rng)
    vel = np.array([0.3, -0.1, 0.2])
    angvel = np.array([50.0, -20.0, 80.0])
    frags = fg.make_fragments(
        parent, g, labels, pos=pos, rot=rot, vel=vel, angvel=angvel, strength=100e6, weibull_m=3.0
    )
    assert len(frags) == labels.max() >= 3
    assert sum(f.n_voxels for f in frags) == parent.n_voxels
    m = np.array([f.mass for f in frags])
    assert abs(m.sum() - parent.mass) <= 1e-12 * parent.mass
    p_lin = sum(f.mass * f.vel for f in frags)
    np.testing.assert_allclose(p_lin, parent.mass * vel, rtol=0, atol=1e-12 * parent.mass * np.linalg.norm(vel))
    parent_world = pos + parent.grid_to_body(g.points) @ rot.T  # parent voxels in the world
    for lab, f in enumerate(frags, start=1):
        mine = labels[g.mask] == lab
        np.testing.assert_allclose(f.pos, parent_world[mine].mean(axis=0), rtol=0, atol=1e-9 * H)
        # the fragment's own voxels, placed by its pose, are the parent's voxels
        fw = f.pos + f.particle.voxel_centres("body") @ f.rot.T
        a = np.round(np.sort(fw.view("f8,f8,f8"), axis=0).view(np.float64).reshape(-1, 3) / H, 6)
        b = np.round(np.sort(parent_world[mine].view("f8,f8,f8"), axis=0).view(np.float64).reshape(-1, 3) / H, 6)
        np.testing.assert_allclose(a, b, atol=1e-6)
        np.testing.assert_allclose(f.rot.T @ f.rot, np.eye(3), atol=1e-12)
        assert np.linalg.det(f.rot) == pytest.approx(1.0)
        np.testing.assert_allclose(f.vel, vel + np.cross(angvel, f.pos - pos), rtol=1e-12)
        np.testing.assert_array_equal(f.angvel, angvel)
        want = 100e6 * (f.particle.equivalent_diameter / parent.equivalent_diameter) ** (-1.0)
        assert f.strength == pytest.approx(want, rel=1e-12)
        assert f.particle.density == parent.density and f.particle.voxel_size == parent.voxel_size


def test_make_fragments_checks_labels():
    parent = ImageParticle.from_mask(grains.sphere(12), H, density=2650.0)
    g = fr.GrainVoxels.from_particle(parent)
    bad = g.mask.astype(np.int32)
    bad[tuple(g.index[0])] = 0  # a voxel without a label
    kw = dict(pos=np.zeros(3), rot=np.eye(3), vel=np.zeros(3), angvel=np.zeros(3), strength=1.0, weibull_m=3.0)
    with pytest.raises(ValueError, match="on every grain voxel"):
        fg.make_fragments(parent, g, bad, **kw)
    outside = g.mask.astype(np.int32)
    outside[0, 0, 0] = 1  # a label on the background
    with pytest.raises(ValueError, match="0 outside the grain"):
        fg.make_fragments(parent, g, outside, allow_partial=True, **kw)
    with pytest.raises(ValueError, match="box shape"):
        fg.make_fragments(parent, g, bad[1:], **kw)
    # with allow_partial, the unlabelled voxel is left to the caller (it becomes fines)
    (f,) = fg.make_fragments(parent, g, bad, allow_partial=True, **kw)
    assert f.n_voxels == parent.n_voxels - 1


def test_minimum_fragment_physical_size_and_voxel_floor():
    """The larger of the physical minimum and the voxel floor applies, and says which."""
    v0 = 4.0e-10  # m³, a 0.9 mm grain
    h = 0.75e-3 / 48
    m = fg.minimum_fragment(h, original_volume=v0, fraction=0.01, floor_voxels=64)
    assert m.limit == "fraction" and not m.floor_binds
    assert m.volume == m.physical_volume == pytest.approx(0.01 * v0, rel=1e-15)
    assert m.voxels == int(np.ceil(0.01 * v0 / h**3))
    assert m.diameter == pytest.approx((6 * 0.01 * v0 / np.pi) ** (1 / 3), rel=1e-12)
    # the same grain on a coarse image: 64 voxels are more than 1 % of it
    coarse = fg.minimum_fragment(4 * h, original_volume=v0, fraction=0.01, floor_voxels=64)
    assert coarse.limit == "voxels" and coarse.floor_binds and coarse.voxels == 64
    assert coarse.volume == pytest.approx(64 * (4 * h) ** 3, rel=1e-15)
    assert "voxel floor" in coarse.describe()
    # a length overrides the fraction; refining the image keeps the physical volume
    a = fg.minimum_fragment(h, original_volume=v0, fraction=0.01, size=0.2e-3)
    b = fg.minimum_fragment(h / 2, original_volume=v0, fraction=0.01, size=0.2e-3)
    assert a.limit == b.limit == "size" and a.volume == b.volume == pytest.approx(np.pi / 6 * 0.2e-3**3)
    assert b.voxels == pytest.approx(8 * a.voxels, abs=8)
    # an exact multiple of the voxel volume is not rounded up
    assert fg.minimum_fragment(1e-5, original_volume=1e-12, fraction=0.1, floor_voxels=1).voxels == 100


@pytest.mark.parametrize("kw, name", [
    (dict(voxel_size=0.0), "voxel_size"),
    (dict(original_volume=-1.0), "original_volume"),
    (dict(fraction=0.5), "fraction"),
    (dict(fraction=float("nan")), "fraction"),
    (dict(size=0.0), "size"),
    (dict(floor_voxels=0), "floor_voxels"),
])
def test_minimum_fragment_refuses_bad_input(kw, name):
    args = dict(voxel_size=1e-5, original_volume=1e-12, fraction=0.01, size=None, floor_voxels=64)
    args.update(kw)
    h = args.pop("voxel_size")
    with pytest.raises(ValueError, match=name):
        fg.minimum_fragment(h, **args)


def test_fines_of_pieces_carry_mass_momentum_and_rigid_kinetic_energy():
    parent = ImageParticle.from_mask(grains.angular_grain(20, seed=3), H, density=2650.0)
    g = fr.GrainVoxels.from_particle(parent)
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rot = q * np.sign(np.linalg.det(q))
    pos, v, w = np.array([1e-3, 0, 2e-3]), np.array([0.1, 0.2, -0.3]), np.array([30.0, -10.0, 5.0])
    allf = fg.fines_of_pieces(parent, g.points, pos=pos, rot=rot, vel=v, angvel=w)
    assert allf.n_voxels == parent.n_voxels and allf.mass == parent.mass and allf.volume == parent.volume
    np.testing.assert_allclose(allf.centroid, pos, atol=1e-9 * H)
    np.testing.assert_allclose(allf.momentum, parent.mass * v, rtol=1e-12)
    iw = rot @ np.diag(parent.inertia) @ rot.T
    assert allf.kinetic_energy == pytest.approx(0.5 * parent.mass * v @ v + 0.5 * w @ iw @ w, rel=1e-12)
    # two halves add up to the whole (mass, momentum, kinetic energy: a rigid partition)
    half = g.points[:, 0] < np.median(g.points[:, 0])
    a = fg.fines_of_pieces(parent, g.points[half], pos=pos, rot=rot, vel=v, angvel=w)
    b = fg.fines_of_pieces(parent, g.points[~half], pos=pos, rot=rot, vel=v, angvel=w)
    assert a.n_voxels + b.n_voxels == parent.n_voxels
    np.testing.assert_allclose(a.momentum + b.momentum, allf.momentum, rtol=1e-12)
    assert a.kinetic_energy + b.kinetic_energy == pytest.approx(allf.kinetic_energy, rel=1e-12)
    none = fg.fines_of_pieces(parent, np.zeros((0, 3)), pos=pos, rot=rot, vel=v, angvel=w)
    assert none.mass == 0.0 and none.kinetic_energy == 0.0 and np.all(none.momentum == 0.0)


def test_mechanism_names_with_fines():
    assert fg.mechanism([], 1.0, fines_mass=1.0) == "comminution"
    assert fg.mechanism([0.9], 1.0, fines_mass=0.1) == "chipping"
    assert fg.mechanism([0.9], 1.0) == "none"
    assert fg.mechanism([0.5, 0.4], 1.0, fines_mass=0.1) == "splitting"


def test_merge_fines_adds_up_the_parts_as_one_rigid_partition():
    parent = ImageParticle.from_mask(grains.angular_grain(20, seed=3), H, density=2650.0)
    g = fr.GrainVoxels.from_particle(parent)
    pos, v, w = np.array([1e-3, 0, 2e-3]), np.array([0.1, 0.2, -0.3]), np.array([30.0, -10.0, 5.0])
    kw = dict(pos=pos, rot=np.eye(3), vel=v, angvel=w)
    third = np.arange(g.points.shape[0]) % 3
    parts = [fg.fines_of_pieces(parent, g.points[third == k], **kw) for k in range(3)]
    whole = fg.fines_of_pieces(parent, g.points, **kw)
    m = fg.merge_fines([parts[0], None, parts[1], fg.FinesPart.empty(pos), parts[2]], pos)
    assert m.n_voxels == whole.n_voxels and m.volume == pytest.approx(whole.volume, rel=1e-14)
    assert m.mass == pytest.approx(whole.mass, rel=1e-14)
    np.testing.assert_allclose(m.momentum, whole.momentum, rtol=1e-12)
    np.testing.assert_allclose(m.centroid, whole.centroid, rtol=0, atol=1e-9 * H)
    assert m.kinetic_energy == pytest.approx(whole.kinetic_energy, rel=1e-12)
    assert fg.merge_fines([parts[1]], pos) is parts[1]
    empty = fg.merge_fines([None, fg.FinesPart.empty(pos)], pos)
    assert empty.n_voxels == 0 and empty.mass == 0.0 and np.all(empty.centroid == pos)


def test_fragment_of_points_is_the_fragment_of_the_nearest_voxel():
    """Against brute force over the parent's voxel centres (voxels of no fragment: -1)."""
    parent = ImageParticle.from_mask(grains.angular_grain(24, seed=5), H, density=2650.0)
    g = fr.GrainVoxels.from_particle(parent)
    c = g.points.mean(axis=0)
    labels, _ = fg.label_pieces(g.mask, fg.sheet_codes(g.points, [_plane_sheet(g, c, [1.0, 0.2, 0.1])]))
    frags = fg.make_fragments(parent, g, labels, pos=np.zeros(3), rot=np.eye(3), vel=np.zeros(3),
                              angvel=np.zeros(3), strength=1e8, weibull_m=3.0)
    assert len(frags) == 2
    # the second fragment's voxels "left as fines": pass only the first
    rng = np.random.default_rng(4)
    nodes = parent.body_to_grid(parent.nodes)
    pts = np.r_[nodes + rng.normal(scale=0.3 * H, size=nodes.shape), g.points[rng.choice(g.n_voxels, 200)]]
    got = fg.fragment_of_points(g, frags[:1], pts)
    first = np.zeros(g.n_voxels, dtype=bool)
    first[labels[g.mask] == 1] = True
    d2 = np.concatenate([np.sort(np.linalg.norm(pts[k:k + 100, None] - g.points[None], axis=2), axis=1)[:, :2]
                         for k in range(0, pts.shape[0], 100)])
    idx = np.concatenate([np.argmin(np.linalg.norm(pts[k:k + 100, None] - g.points[None], axis=2), axis=1)
                          for k in range(0, pts.shape[0], 100)])
    want = np.where(first[idx], 0, -1)
    # ties between two voxels at the same distance may go either way: compare the rest
    clear = d2[:, 1] - d2[:, 0] > 1e-6 * H
    assert clear.sum() > 0.5 * pts.shape[0]
    np.testing.assert_array_equal(got[clear], want[clear])
    assert set(np.unique(got)) == {-1, 0}


def test_a_sliver_with_no_surface_of_its_own_joins_its_neighbour():
    """A rod one voxel thick on a block: the parent's smoothed field is outside on it, so the rod alone
    (bounded by that field) has no zero level; it joins the block, and no voxel is lost."""
    m = np.zeros((24, 24, 34), dtype=bool)
    m[2:22, 2:22, 2:22] = True
    m[11, 11, 22:32] = True  # the rod
    parent = ImageParticle.from_mask(m, H, density=2650.0)
    g = fr.GrainVoxels.from_particle(parent)
    fin = np.zeros(m.shape, dtype=bool)
    fin[11, 11, 22:32] = True
    idx = np.rint(g.points / H).astype(int)  # the input mask's index of each grain voxel
    on_fin = fin[tuple(idx.T)]
    assert on_fin.sum() == fin.sum()
    labels = np.zeros(g.mask.shape, dtype=np.int32)
    labels[tuple(g.index.T)] = np.where(on_fin, 2, 1)
    with pytest.raises(ValueError, match="Surface level"):  # the rod alone, bounded by the parent's field
        ImageParticle.from_mask(fin, H, density=2650.0, parent=parent)
    frags = fg.make_fragments(parent, g, labels, pos=np.zeros(3), rot=np.eye(3), vel=np.zeros(3),
                              angvel=np.zeros(3), strength=1e8, weibull_m=3.0)
    assert len(frags) == 1 and frags[0].n_voxels == parent.n_voxels


def test_fragment_of_points_with_the_sheets_splits_at_the_sheet_not_the_voxel_faces():
    """A plane sheet through a layer of voxel centres: those voxels go to one side, so the
    voxel faces lie half a voxel off the sheet; points of a disc centred on the sheet split
    evenly only when their side is read from the sheet."""
    parent = ImageParticle.from_mask(grains.sphere(30), H, density=2650.0)
    g = fr.GrainVoxels.from_particle(parent)
    c = g.points[np.argmin(np.linalg.norm(g.points - g.points.mean(axis=0), axis=1))]  # a voxel centre
    sheet = _plane_sheet(g, c, [1.0, 0.0, 0.0])
    labels, _ = fg.label_pieces(g.mask, fg.sheet_codes(g.points, [sheet]))
    frags = fg.make_fragments(parent, g, labels, pos=np.zeros(3), rot=np.eye(3), vel=np.zeros(3),
                              angvel=np.zeros(3), strength=1e8, weibull_m=3.0)
    assert len(frags) == 2
    y, z = np.meshgrid(np.linspace(-2, 2, 41), np.linspace(-2, 2, 41), indexing="ij")
    keep = y**2 + z**2 <= 4.0
    disc = c + H * np.c_[np.zeros(keep.sum()), y[keep], z[keep]]  # a disc of radius 2 voxels in the sheet's plane,
    disc = np.concatenate([disc + H * np.array([dx, 0, 0]) for dx in np.arange(-1.8, 1.9, 0.4)])  # thickened
    by_sheet = fg.fragment_of_points(g, frags, disc, sheets=[sheet])
    by_voxel = fg.fragment_of_points(g, frags, disc)
    assert set(np.unique(by_sheet)) == {0, 1}
    assert np.mean(by_sheet == 0) == pytest.approx(0.5, abs=0.01)
    assert abs(np.mean(by_voxel == 0) - 0.5) >= 0.09  # one layer of ten on the wrong side


def _cube_parent():
    """A 12-voxel cube (sharp corners: the smoothing rounds a corner voxel off the surface)."""
    mask = np.zeros((14, 14, 14), bool)
    mask[1:13, 1:13, 1:13] = True
    parent = ImageParticle.from_mask(mask, 1e-4, density=2650.0)
    return parent, fr.GrainVoxels.from_particle(parent)


def _fragments(parent, grain, labels, **kw):
    return fg.make_fragments(parent, grain, labels, pos=np.zeros(3), rot=np.eye(3), vel=np.zeros(3),
                             angvel=np.zeros(3), strength=1e7, weibull_m=3.0, **kw)


def test_a_piece_without_a_surface_that_touches_another_only_along_an_edge_joins_it():
    """The cube's corner voxel alone has no surface (its bounded, smoothed field never reaches zero);
    it touches the other piece only along an edge (no shared face), and joins it all the same."""
    parent, grain = _cube_parent()
    corner = (1, 1, 1)
    alone = np.zeros(grain.mask.shape, np.int32)
    alone[corner] = 1
    with pytest.raises(fg.UnresolvedPiece, match="1 voxels has no surface"):
        _fragments(parent, grain, alone, allow_partial=True)  # alone: nothing to join
    labels = np.zeros(grain.mask.shape, np.int32)
    labels[2:6, 2:6, 1:5] = 2  # voxel (2, 2, 1) is the corner voxel's edge neighbour; no face is shared
    labels[corner] = 1
    (piece,) = _fragments(parent, grain, labels, allow_partial=True)
    assert piece.n_voxels == 64 + 1
    assert piece.mass == pytest.approx(65 * 2650.0 * 1e-12, rel=1e-12)


def test_a_grain_whose_remaining_piece_cannot_be_resolved_is_comminuted(monkeypatch):
    """When what the sheets leave is a piece with no surface and nothing to join, the grain is fines
    (all its mass), not an error that stops the run."""
    from idem_yade.breakage import breaker

    particle = ImageParticle.from_mask(grains.sphere(24), 1e-3 / 24, density=2650.0)
    z = particle.nodes[:, 2]
    top, bottom = particle.nodes[[np.argmax(z)]], particle.nodes[[np.argmin(z)]]

    def unresolved(*args, **kwargs):
        raise fg.UnresolvedPiece("a piece of 3 voxels has no surface of its own and touches no other piece")

    monkeypatch.setattr(fg, "make_fragments", unresolved)
    res = breaker.break_particle(particle, pos=np.zeros(3), rot=np.eye(3), vel=np.zeros(3), angvel=np.zeros(3),
                                 patch_points=np.vstack([top, bottom]), patch_forces=np.array([[0, 0, -60.0], [0, 0, 60.0]]),
                                 patch_radii=np.full(2, 2e-5), strength=1e6,
                                 config=breaker.BreakageConfig(strength=1e6, cascade=False))
    assert res.broken and res.mechanism == "comminution"
    assert "cannot be resolved" in res.reason
    assert not res.fragments
    assert res.fines.mass == pytest.approx(particle.mass, rel=1e-12)
