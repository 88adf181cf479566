"""ImageParticle: mass properties, frames and surface nodes against analytic shapes."""

import math

import numpy as np
import pytest

from idem_yade.particles.particle import ImageParticle

H = 1.0e-5  # 10 µm voxels
RHO = 2650.0


def _ellipsoid_mask(semi, rotation=np.eye(3), pad=2):
    """Voxel centres inside the ellipsoid; an even grid, so a sphere of radius R is 2R voxels across."""
    semi = np.asarray(semi, float)
    n = int(np.ceil(2 * semi.max())) + 2 * pad
    c = (n - 1) / 2.0
    x = np.arange(n) - c
    pts = np.stack(np.meshgrid(x, x, x, indexing="ij"), axis=-1)
    local = pts @ rotation  # rows: R^T x
    return np.sum((local / semi) ** 2, axis=-1) <= 1.0, c


@pytest.fixture(scope="module")
def sphere():
    R = 20.0
    mask, c = _ellipsoid_mask([R, R, R])
    return ImageParticle.from_mask(mask, H, density=RHO), R, c


def test_sphere_volume_and_inertia(sphere):
    p, R, _ = sphere
    Rm = R * H
    V = 4.0 / 3.0 * math.pi * Rm**3
    assert p.volume == pytest.approx(V, rel=0.01)
    assert p.mass == pytest.approx(RHO * p.volume, rel=1e-12)
    np.testing.assert_allclose(p.inertia, 0.4 * RHO * V * Rm**2, rtol=0.01)
    assert p.equivalent_diameter == pytest.approx(2 * Rm, rel=0.01)


def test_sphere_centroid_nodes_normals(sphere):
    p, R, c = sphere
    np.testing.assert_allclose(p.centroid / H, [c, c, c], atol=0.05)
    r = np.linalg.norm(p.nodes, axis=1) / H
    assert np.abs(r - R).max() < 0.2
    radial = p.nodes / np.linalg.norm(p.nodes, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(np.sum(radial * p.normals, axis=1), -1, 1)))
    assert angle.max() < 5.0
    np.testing.assert_allclose(np.linalg.norm(p.normals, axis=1), 1.0, atol=1e-12)
    # nodes lie on D = 0 of the interpolated field and cover the whole sphere
    d, g = p.distance(p.nodes)
    assert np.abs(d).max() < 1e-3 * H
    assert np.all(np.sum(g * p.normals, axis=1) < 0)  # gradient points inwards
    assert np.abs(p.nodes.mean(axis=0)).max() < 0.5 * H
    assert p.bounding_radius == pytest.approx(R * H, abs=0.3 * H)
    # default spacing of two voxels: about one node per 4 voxel² of surface
    assert 0.15 < p.n_nodes / (4 * math.pi * R**2) < 0.5


def test_sphere_distance_sign_and_depth(sphere):
    p, R, _ = sphere
    d, g = p.distance(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.9 * R * H], [0.0, 1.1 * R * H, 0.0]]))
    assert d[0] > 0.9 * R * H * 0.9
    # two voxels from the surface, inside and outside (smoothing costs up to 0.4 voxel there)
    assert d[1] == pytest.approx(0.1 * R * H, abs=0.4 * H)
    assert d[2] == pytest.approx(-0.1 * R * H, abs=0.4 * H)
    far, gfar = p.distance(np.array([[10 * R * H, 0, 0]]))
    assert far[0] < -1e20 and np.all(gfar == 0)


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def test_rotated_ellipsoid_principal_frame():
    semi = np.array([30.0, 20.0, 12.0])
    Q = _rotation([1.0, 2.0, 0.5], 0.7)
    mask, _ = _ellipsoid_mask(semi, Q)
    p = ImageParticle.from_mask(mask, H, density=RHO)
    a, b, c = semi * H
    m = RHO * 4.0 / 3.0 * math.pi * a * b * c
    exact = m / 5.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])  # about the semi-axes
    # ascending order of moments is about a (smallest), b, c (largest)
    np.testing.assert_allclose(p.inertia, np.sort(exact), rtol=0.015)
    for k in range(3):
        cosang = abs(np.dot(p.axes[:, k], Q[:, k]))
        assert np.degrees(np.arccos(min(1.0, cosang))) < 2.0
    np.testing.assert_allclose(p.axes.T @ p.axes, np.eye(3), atol=1e-12)
    assert np.linalg.det(p.axes) == pytest.approx(1.0)


def test_frames_round_trip_and_origin_shift(sphere):
    p, R, _ = sphere
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(10, 3)) * H
    np.testing.assert_allclose(p.body_to_grid(p.grid_to_body(pts)), pts, atol=1e-18)
    # the same grain embedded elsewhere in a bigger array, with the origin saying where
    mask, _ = _ellipsoid_mask([R, R, R])
    big = np.zeros(tuple(s + 9 for s in mask.shape), bool)
    big[5 : 5 + mask.shape[0], 2 : 2 + mask.shape[1], 7 : 7 + mask.shape[2]] = mask
    q = ImageParticle.from_mask(big, H, density=RHO, origin=-H * np.array([5.0, 2.0, 7.0]))
    np.testing.assert_allclose(q.centroid, p.centroid, atol=1e-15)
    assert q.n_voxels == p.n_voxels
    np.testing.assert_allclose(q.voxel_centres("grid").mean(axis=0), q.centroid, atol=1e-15)


def test_mask_touching_border_is_padded():
    mask = np.ones((6, 6, 6), bool)
    p = ImageParticle.from_mask(mask, H, density=RHO)
    assert p.n_voxels == 216
    np.testing.assert_allclose(p.centroid, 2.5 * H * np.ones(3), atol=1e-15)
    assert p.mask.shape[0] > 6 and not p.mask[0].any()
    # cube inertia: m a²/6
    np.testing.assert_allclose(p.inertia, p.mass * (6 * H) ** 2 / 6.0, rtol=1e-9)


def test_accepts_zero_one_integers():
    mask, _ = _ellipsoid_mask([5, 5, 5])
    p = ImageParticle.from_mask(mask.astype(np.uint8), H, density=RHO)
    assert p.n_voxels == mask.sum()


def test_surface_mesh_closed_and_in_body_frame(sphere):
    p, R, _ = sphere
    v, f = p.surface_mesh()
    assert f.shape[1] == 3 and v.shape[1] == 3
    r = np.linalg.norm(v, axis=1) / H
    assert np.abs(r - R).max() < 0.3
    # closed surface: every edge is shared by exactly two triangles
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)


@pytest.mark.parametrize(
    "kwargs, msg",
    [
        (dict(mask=np.zeros((5, 5, 5), bool)), "empty"),
        (dict(mask=np.full((5, 5, 5), 3, np.uint8)), "binary"),
        (dict(mask=np.arange(125).reshape(5, 5, 5)), "125 distinct values"),
        (dict(mask=np.ones((5, 5), bool)), "3-D"),
        (dict(voxel_size=float("nan")), "voxel_size"),
        (dict(voxel_size=0.0), "voxel_size"),
        (dict(density=-1.0), "density"),
        (dict(density=float("inf")), "density"),
        (dict(node_spacing=0.05 * H), "tenth of the voxel"),
        (dict(smoothing=-1.0), "smoothing"),
    ],
)
def test_bad_input_is_refused(kwargs, msg):
    args = dict(mask=np.ones((4, 4, 4), bool), voxel_size=H, density=RHO)
    args.update(kwargs)
    with pytest.raises(ValueError, match=msg):
        ImageParticle.from_mask(args.pop("mask"), args.pop("voxel_size"), **args)


def test_several_components_refused_or_largest_kept():
    mask = np.zeros((20, 10, 10), bool)
    mask[1:8, 1:8, 1:8] = True
    mask[12:15, 2:5, 2:5] = True
    with pytest.raises(ValueError, match="2 separate 26-connected solids.*largest_component=True"):
        ImageParticle.from_mask(mask, H, density=RHO)
    p = ImageParticle.from_mask(mask, H, density=RHO, largest_component=True)
    assert p.n_voxels == 7**3
    # diagonal contact is 26-connected: one solid
    diag = np.zeros((8, 8, 8), bool)
    diag[1:4, 1:4, 1:4] = True
    diag[4:7, 4:7, 4:7] = True
    assert ImageParticle.from_mask(diag, H, density=RHO).n_voxels == 54


def test_arrays_are_read_only(sphere):
    p, _, _ = sphere
    with pytest.raises(ValueError):
        p.nodes[0, 0] = 1.0


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 1, 1), (10, 10, 1)])
def test_tiny_and_thin_grains_keep_a_surface(shape):
    """Fragments can be a few voxels: the smoothing is capped so the surface survives."""
    p = ImageParticle.from_mask(np.ones(shape, bool), H, density=RHO, min_voxels_across=0)  # as a fragment
    assert p.n_voxels == np.prod(shape)
    assert p.n_nodes >= 4
    assert p.smoothing < 2.0
    d, _ = p.distance(np.zeros((1, 3)))
    assert d[0] > 0  # the centroid is inside
    assert p.bounding_radius < 0.75 * max(shape) * H + H


def test_complementary_fragments_share_their_common_face():
    """Two halves of one grain (as breakage makes them) must not overlap along the cut:
    nodes of one lie on the zero level of the other (no spurious springs at birth)."""
    R = 16.0
    mask, c = _ellipsoid_mask([R, R, R])
    idx = np.indices(mask.shape)
    cut = (idx[0] - c) + 0.4 * (idx[1] - c) + 0.05 * (idx[2] - c) ** 2 / R > 0  # curved cut
    a = ImageParticle.from_mask(mask & cut, H, density=RHO)
    b = ImageParticle.from_mask(mask & ~cut, H, density=RHO)
    assert a.n_voxels + b.n_voxels == mask.sum()
    # a's nodes in b's body frame; both grid frames are the input's
    pts = b.grid_to_body(a.body_to_grid(a.nodes))
    d, _ = b.distance(pts)
    assert d.max() < 1e-3 * H
    pts = a.grid_to_body(b.body_to_grid(b.nodes))
    d, _ = a.distance(pts)
    assert d.max() < 1e-3 * H


def test_fragments_inherit_the_parents_nodes_on_their_outer_surface():
    """A fragment keeps its parent's nodes where its surface is the parent's, and gets new
    nodes only on the cut: its contacts at birth are its parent's, node for node."""
    R = 16.0
    mask, c = _ellipsoid_mask([R, R, R])
    parent = ImageParticle.from_mask(mask, H, density=RHO)
    idx = np.indices(mask.shape)
    cut = (idx[0] - c) > 0.3
    parent_grid = parent.body_to_grid(parent.nodes)
    a = ImageParticle.from_mask(mask & cut, H, density=RHO, parent=parent)
    a_grid = a.body_to_grid(a.nodes)
    # every node of a is either a parent node (bit for bit) or a new one on the cut
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(parent_grid).query(a_grid)
    inherited = dist < 1e-9 * H  # the same points, up to the body <-> grid round trip
    far = a_grid[:, 0] / H - c > 3.0  # well away from the cut plane x = c + 0.5
    assert inherited[far].all()
    new = a_grid[~inherited]
    assert np.all(np.abs(new[:, 0] / H - (c + 0.5)) < 3.0)  # new nodes on (or at the rim of) the cut
    # the parent's nodes on that side are all there
    side = parent_grid[:, 0] / H - c > 3.0
    back, _ = cKDTree(a_grid).query(parent_grid[side])
    assert back.max() < 1e-9 * H
    # normals still unit and outward
    np.testing.assert_allclose(np.linalg.norm(a.normals, axis=1), 1.0, atol=1e-12)
