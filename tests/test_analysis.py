"""Analysis: rotations and Euler angles, energies, mass fractions, displacements, contact forces, readers."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from idem_yade.results import analysis as an


def _wxyz(rot):
    x, y, z, w = rot.as_quat().T
    return np.stack([w, x, y, z], axis=-1)


@pytest.fixture(scope="module")
def rotations():
    return Rotation.random(200, random_state=np.random.default_rng(7).integers(2**31))


def test_quat_to_matrix_matches_scipy(rotations):
    np.testing.assert_allclose(an.quat_to_matrix(_wxyz(rotations)), rotations.as_matrix(), atol=1e-12)
    # not normalised on input: normalised here
    np.testing.assert_allclose(an.quat_to_matrix([2.0, 0, 0, 0]), np.eye(3))
    with pytest.raises(ValueError, match="not a rotation"):
        an.quat_to_matrix([[1, 0, 0, 0], [0, 0, 0, 0]])
    with pytest.raises(ValueError, match="shape"):
        an.quat_to_matrix([1, 0, 0])


def test_quat_multiply_composes_rotations(rotations):
    a, b = rotations[:100], rotations[100:]
    prod = an.quat_multiply(_wxyz(a), _wxyz(b))
    np.testing.assert_allclose(an.quat_to_matrix(prod), (a * b).as_matrix(), atol=1e-12)
    q = _wxyz(a)
    ident = an.quat_multiply(q, an.quat_conjugate(q))
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (100, 1)), atol=1e-12)


@pytest.mark.parametrize("convention, scipy_seq", [("xyz", "xyz"), ("zxz", "ZXZ")])
def test_euler_angles_match_scipy(rotations, convention, scipy_seq):
    got = an.euler_angles(_wxyz(rotations), convention=convention)
    np.testing.assert_allclose(got, rotations.as_euler(scipy_seq), atol=1e-9)
    # and they rebuild the rotation
    back = Rotation.from_euler(scipy_seq, got)
    np.testing.assert_allclose(back.as_matrix(), rotations.as_matrix(), atol=1e-9)


@pytest.mark.parametrize(
    "axis, angle, expect",
    [
        ("x", 0.5, (0.5, 0.0, 0.0)),
        ("y", -0.3, (0.0, -0.3, 0.0)),
        ("z", 2.0, (0.0, 0.0, 2.0)),
        ("z", math.pi, (0.0, 0.0, math.pi)),
    ],
)
def test_euler_angles_of_known_rotations(axis, angle, expect):
    q = _wxyz(Rotation.from_euler(axis, angle))
    np.testing.assert_allclose(an.euler_angles(q), expect, atol=1e-12)


def test_euler_angles_at_gimbal_lock():
    # β = 90°: only α - γ is defined; α is set to 0 and the matrix is rebuilt exactly
    rot = Rotation.from_euler("xyz", [0.4, math.pi / 2, 0.1])
    e = an.euler_angles(_wxyz(rot))
    assert e[0] == 0.0 and e[1] == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(Rotation.from_euler("xyz", e).as_matrix(), rot.as_matrix(), atol=1e-6)
    for theta in (0.0, math.pi):
        rot = Rotation.from_euler("ZXZ", [0.3, theta, 0.5])
        e = an.euler_angles(_wxyz(rot), convention="zxz")
        assert e[0] == 0.0
        np.testing.assert_allclose(Rotation.from_euler("ZXZ", e).as_matrix(), rot.as_matrix(), atol=1e-6)
    with pytest.raises(ValueError, match="convention"):
        an.euler_angles([1, 0, 0, 0], convention="zyx")


def test_kinetic_energy_of_a_known_state():
    m = np.array([2.0, 3.0])
    inertia = np.array([[1.0, 2.0, 3.0], [1.0, 1.0, 1.0]])
    # grain 0: body x → world y (90° about z); spinning about world y = its body x (I = 1)
    q = np.array([[math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)], [1, 0, 0, 0]])
    v = np.array([[1.0, 0, 0], [0, 2.0, 0]])
    w = np.array([[0, 5.0, 0], [0, 0, 0]])
    ke = an.kinetic_energy(m, inertia, q, v, w)
    assert ke.translational == pytest.approx(0.5 * 2 * 1 + 0.5 * 3 * 4, rel=1e-14)
    assert ke.rotational == pytest.approx(0.5 * 1.0 * 25.0, rel=1e-12)
    assert ke.total == pytest.approx(ke.translational + ke.rotational)
    # the same spin about world x is about body y (I = 2)
    ke2 = an.kinetic_energy(m[:1], inertia[:1], q[:1], v[:1] * 0, [[5.0, 0, 0]])
    assert ke2.rotational == pytest.approx(0.5 * 2.0 * 25.0, rel=1e-12)
    assert an.kinetic_energy(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)),
                             np.zeros((0, 3))).total == 0.0
    with pytest.raises(ValueError, match="same length"):
        an.kinetic_energy(m, inertia[:1], q, v, w)


def test_mass_fractions_are_per_original_grain():
    """Fig. 15: m_grain / m_(its original grain); the share of the total is a separate quantity."""
    # originals 7 (6 kg, broken into 1, 2, 3 kg) and 9 (2 kg, unbroken)
    mass, orig = [1.0, 2.0, 3.0, 2.0], [7, 7, 7, 9]
    per = an.grain_mass_fractions(mass, orig, [9, 7], [2.0, 6.0])
    np.testing.assert_allclose(per, [1 / 6, 1 / 3, 1 / 2, 1.0], rtol=1e-15)
    f = an.mass_fractions(mass, orig, [9, 7], [2.0, 6.0])
    assert (f.min, f.mean, f.max) == pytest.approx((1 / 6, (1 / 6 + 1 / 3 + 1 / 2 + 1) / 4, 1.0))
    share = an.mass_shares(mass, 8.0)
    assert (share.min, share.mean, share.max) == pytest.approx((1 / 8, 1 / 4, 3 / 8))
    assert math.isnan(an.mass_fractions([], [], [9], [2.0]).mean)
    assert math.isnan(an.mass_shares([], 1.0).mean)
    with pytest.raises(ValueError, match="initial_total_mass"):
        an.mass_shares([1.0], 0.0)
    with pytest.raises(ValueError, match=r"original ids \[5\]"):
        an.grain_mass_fractions([1.0], [5], [9, 7], [2.0, 6.0])
    with pytest.raises(ValueError, match="initial_mass of original 9"):
        an.grain_mass_fractions([1.0], [9], [9], [0.0])


def breakage_run(out):
    """A short standalone three-particle run that breaks grains (about 2 s): its output directory.

    16-voxel grains, σ_B = 20 MPa, the top wall at 5 m/s: three to four breakages in
    24,000 steps of 1 ns, a VTK frame every 4,000 steps and one after the first breakage.
    """
    from idem_yade.experiments.setups import ThreeParticleSetup
    from idem_yade.runner import run_standalone

    setup = ThreeParticleSetup(grain_voxels=16, strength=20e6, top_velocity=5.0, output_every=500,
                               vtk_every=4000, check_every=100)
    sim = run_standalone(setup, out, progress=False, n_steps=24000)
    assert len(sim.events) >= 2, "the run meant to break grains did not"
    return out


@pytest.fixture(scope="module")
def broken_run(tmp_path_factory):
    return breakage_run(tmp_path_factory.mktemp("broken") / "run")


def test_fragments_of_an_original_add_up_to_one_at_every_step(broken_run):
    """The paper's mass fractions of one original grain's pieces and its fines sum to 1 at every output row."""
    run = an.load_run(broken_run)
    g = run.grains
    assert run.events["step"].size >= 2 and np.unique(g["original_id"]).size == 3
    originals = list(run.attrs["original_ids"])
    m0 = dict(zip(originals, run.attrs["original_initial_mass"]))
    n_checked = 0
    for k_row, step in enumerate(run.series["step"]):
        rows = an.rows_at_step(g, step)
        for o in np.unique(rows["original_id"]):
            frac = rows["mass_fraction"][rows["original_id"] == o]
            fines = run.series["fines_mass_original"][k_row, originals.index(o)] / m0[o]
            assert frac.sum() + fines == pytest.approx(1.0, rel=1e-12), (step, o)
            n_checked += 1
        # the series' mean is the mean of those fractions (not 1 / grain count)
        k = int(np.flatnonzero(run.series["step"] == step)[0])
        assert run.series["mass_fraction_mean"][k] == pytest.approx(rows["mass_fraction"].mean(), rel=1e-12)
        left = 1.0 - run.series["fines_mass"][k] / sum(m0.values())  # the grains' share, the fines aside
        assert run.series["mass_share_mean"][k] == pytest.approx(left / rows["id"].size, rel=1e-12)
    assert n_checked >= 3 * run.n_rows
    # breakage lowered the mean fraction below 1 and the smallest piece is a fraction of its original
    assert run.series["mass_fraction_mean"][0] == 1.0 and run.series["mass_fraction_mean"][-1] < 1.0
    assert run.series["mass_fraction_min"][-1] < 0.8


def test_rotation_increments_compose_to_the_cumulative_rotation(rotations):
    """Fig. 17 a-c: the per-row increments, applied in turn, rebuild the cumulative rotation."""
    path = rotations[:6]
    e = path.as_euler("xyz")[:, None, :]  # (T, 1, 3)
    inc = an.rotation_increments(e)
    assert np.isnan(inc[0]).all()
    rebuilt = path[0]
    for k in range(1, 6):
        rebuilt = Rotation.from_euler("xyz", inc[k, 0]) * rebuilt
        np.testing.assert_allclose(rebuilt.as_matrix(), path[k].as_matrix(), atol=1e-9)
    # a steady spin of 0.01 rad about z per row: increments (0, 0, 0.01), mean |angle| 0.01 / 3
    spin = np.stack([np.zeros(5), np.zeros(5), 0.01 * np.arange(5)], axis=1)
    np.testing.assert_allclose(an.rotation_increments(spin)[1:], [[0, 0, 0.01]] * 4, atol=1e-12)
    np.testing.assert_allclose(an.mean_rotation_increment(spin)[1:], 0.01 / 3, atol=1e-12)
    # a NaN row (no grain) gives NaN increments on both sides of it
    spin[2] = np.nan
    assert np.isnan(an.rotation_increments(spin)[2:4]).all() and np.isfinite(an.rotation_increments(spin)[4]).all()
    with pytest.raises(ValueError, match="shape"):
        an.rotation_increments(np.zeros((4, 2)))
    assert an.PAPER_AXIS_NAMES == {"x": "roll", "y": "yaw", "z": "pitch"}


def test_displacement_of_original_material():
    ids0, pos0 = np.array([5, 9]), np.array([[0.0, 0, 0], [1.0, 0, 0]])
    # grain 5 broke into two pieces 1 kg and 3 kg, their centre of mass moved by (0, 0, 1)
    mass = np.array([1.0, 3.0, 2.0])
    pos = np.array([[-3.0, 0, 1], [1.0, 0, 1], [1.0, 2.0, 0]])
    orig = np.array([5, 5, 9])
    d = an.original_displacements(mass, pos, orig, ids0, pos0)
    np.testing.assert_allclose(d, [[0, 0, 1], [0, 2, 0]], atol=1e-15)
    assert an.mean_displacement(mass, pos, orig, ids0, pos0) == pytest.approx(1.5)
    with pytest.raises(ValueError, match="original ids"):
        an.original_displacements(mass, pos, [5, 5, 7], ids0, pos0)
    # an original with nothing left gives NaN and is left out of the mean
    d = an.original_displacements(mass[:2], pos[:2], orig[:2], ids0, pos0)
    assert np.isnan(d[1]).all()
    assert an.mean_displacement(mass[:2], pos[:2], orig[:2], ids0, pos0) == pytest.approx(1.0)


def test_largest_descendants():
    idx = an.largest_descendants([5, 5, 9, 5], [1.0, 3.0, 2.0, 3.0], [5, 9, 11])
    assert idx.tolist() == [1, 2, -1]


def test_wall_axial_force_sign():
    # grains push the top wall (normal -z, into the domain) upwards: compressive, positive
    assert an.wall_axial_force([0, 0, 4.0], [0, 0, -1.0]) == pytest.approx(4.0)
    assert an.wall_axial_force([[0, 0, -4.0]], [[0, 0, 1.0]]).tolist() == [4.0]


def test_contact_forces_and_chains():
    force = np.array([[3.0, 4.0, 0], [0, 0, 1.0], [0, 0, 100.0], [0, 2.0, 0]])
    wall = np.array([False, False, True, False])
    assert an.mean_contact_force(force, wall) == pytest.approx((5 + 1 + 2) / 3)
    assert an.mean_contact_force(np.zeros((0, 3)), np.zeros(0, bool)) == 0.0
    assert an.force_chains(force, wall).tolist() == [True, False, False, False]
    assert an.force_chains(force, wall, include_walls=True).tolist() == [True, False, True, False]
    assert an.force_chains(force, wall, threshold=1.5).tolist() == [True, False, False, True]
    # equal forces (or a single contact) all belong to the chain; zero forces never
    assert an.force_chains([[0, 0, 2.0]] * 3, [False] * 3).all()
    assert not an.force_chains(np.zeros((2, 3)), [False, False]).any()


def test_readers_refuse_a_directory_without_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="timeseries.h5"):
        an.load_timeseries(tmp_path)


def test_readers_round_trip(tmp_path):
    from idem_yade.results.output import Recorder, Snapshot

    with Recorder(tmp_path / "o", params={"mu": 0.4, "name": "tiny"}, vtk_every=None, shapes=False) as rec:
        for k in range(3):
            rec.record(Snapshot(step=k, time=k * 1e-9, ids=[0, 1], original_ids=[0, 1], parent_ids=[-1, -1],
                                generation=[0, 0], mass=[1.0, 2.0], inertia=[[1, 1, 1]] * 2,
                                pos=[[0, 0, k], [0, 0, 5]], quat=[[1, 0, 0, 0]] * 2, vel=[[0, 0, 0]] * 2,
                                angvel=[[0, 0, 0]] * 2, contact_pairs=[[0, 1]], contact_wall=[False],
                                contact_force=[[0, 0, 2.0 + k]], contact_point=[[0, 0, 2.5]]))
        rec.record_event(1, 1e-9, 0, [2, 3, 4], [0.2, 0.3, 0.5], 1e8, 9e7, "fragmentation", n_couples=2)
    run = an.load_run(tmp_path / "o")
    assert run.params == {"mu": 0.4, "name": "tiny"} == an.load_params(tmp_path / "o")
    assert run.n_rows == 3 and run.attrs["original_ids"] == [0, 1]
    assert run.series["mean_displacement"].tolist() == pytest.approx([0.0, 0.5, 1.0])
    g = an.rows_at_step(run.grains, 2)
    assert g["id"].tolist() == [0, 1] and g["pos"][0].tolist() == [0, 0, 2]
    c = an.rows_at_step(an.load_contacts(tmp_path / "o"), 1)
    assert c["force"].tolist() == [[0, 0, 3.0]] and c["wall"].dtype == bool
    ev = an.load_events(tmp_path / "o")
    assert ev["fragments"][0].tolist() == [2, 3, 4] and ev["masses"][0].sum() == pytest.approx(1.0)
    assert ev["mechanism"].tolist() == ["fragmentation"] and ev["n_couples"].tolist() == [2]
    assert an.load_shapes(tmp_path / "o")["id"].size == 0
    assert an.load_grains(tmp_path / "o")["step"].tolist() == [0, 0, 1, 1, 2, 2]


# ---------------------------------------------------------------------------
# grading and relative breakage (issue 12)
# ---------------------------------------------------------------------------


def test_grading_curve_counts_mass_passing_with_the_fines_as_the_smallest_class():
    sizes = np.array([0.4e-3, 0.1e-3, 0.2e-3])
    masses = np.array([4.0, 1.0, 2.0])
    sieves = np.array([0.05e-3, 0.1e-3, 0.15e-3, 0.2e-3, 1e-3])
    f = an.grading_curve(sizes, masses, sieves, fines_mass=3.0)
    # total 10 kg: fines 3 pass everything; the 0.1 mm grain passes the 0.1 mm sieve (d <= s)
    np.testing.assert_allclose(f, [0.3, 0.4, 0.4, 0.6, 1.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(an.grading_curve(sizes, masses, sieves), [0.0, 1 / 7, 1 / 7, 3 / 7, 1.0])
    s = an.sieve_sizes(0.1e-3, 0.8e-3, 4)
    np.testing.assert_allclose(s, [0.1e-3, 0.2e-3, 0.4e-3, 0.8e-3], rtol=1e-12)
    with pytest.raises(ValueError, match="d_min"):
        an.sieve_sizes(1e-3, 1e-4)
    with pytest.raises(ValueError, match="fines_mass"):
        an.grading_curve(sizes, masses, sieves, fines_mass=-1.0)
    with pytest.raises(ValueError, match="no mass"):
        an.grading_curve(np.zeros(0), np.zeros(0), sieves)


def test_grading_area_is_the_integral_of_the_curve_against_log_size():
    rng = np.random.default_rng(2)
    sizes = rng.uniform(0.05e-3, 0.9e-3, 30)
    masses = rng.uniform(0.1, 1.0, 30)
    d_min, d_max = 0.1e-3, 0.8e-3  # some grains below d_min (they count as at d_min), some above d_max
    x = np.linspace(np.log(d_min), np.log(d_max), 200001)
    f = an.grading_curve(sizes, masses, np.exp(x), fines_mass=0.7)
    numeric = np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(x))
    exact = an.grading_area(sizes, masses, d_min, d_max, fines_mass=0.7)
    assert exact == pytest.approx(numeric, rel=1e-4)


def test_relative_breakage_zero_initially_one_at_the_fractal_grading():
    d_max, d_min = 0.75e-3, 0.15e-3
    one = ([d_max], [1.0])
    assert an.relative_breakage(*one, *one, d_min, d_max) == 0.0
    # the ultimate grading, F_u = (d / d_max)^0.5, in many narrow classes and fines below d_min
    edges = np.geomspace(d_min, d_max, 4001)
    fu = (edges / d_max) ** 0.5
    sizes, masses = edges[1:], np.diff(fu)
    br = an.relative_breakage(sizes, masses, *one, d_min, d_max, fines_mass=fu[0])
    assert br == pytest.approx(1.0, abs=1e-3)
    # one grain split into two halves: B_r = ln(2)/3 over the ultimate area
    half = d_max / 2 ** (1 / 3)
    area_u = (1 - (d_min / d_max) ** 0.5) / 0.5
    br = an.relative_breakage([half, half], [0.5, 0.5], *one, d_min, d_max)
    assert br == pytest.approx(np.log(2) / 3 / area_u, rel=1e-12)
    # everything fines: finer than the ultimate grading
    assert an.relative_breakage(np.zeros(0), np.zeros(0), *one, d_min, d_max, fines_mass=1.0) > 1.0
    # two originals of different sizes: B_r measured from their own grading
    two = ([d_max, 0.5e-3], [1.0, 0.3])
    assert an.relative_breakage(*two, *two, d_min, d_max) == 0.0
