"""The oedometer: gradings, labelled images, packing without overlaps, loading stages, outputs (issue 15).

Short versions: 27 grains of about 10 voxels from a grading, 8 grains of a generated
labelled image; each packed (or settled) once per module and compressed a little with
breakage. Tolerances are stated where they are used.
"""

from __future__ import annotations

import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from idem_yade.experiments import OedometerSetup, Stage, setup_from_dict
from idem_yade.experiments.oedometer import grading_sizes, load_pack, save_pack, synthetic_labels
from idem_yade.experiments.packing import scaled_particle, settle_box
from idem_yade.hosts.standalone import StandaloneHost
from idem_yade.mechanics import Engine, Scene, WallServo, coordination_number
from idem_yade.particles import grains
from idem_yade.particles.labels import label_masks, load_labels, particles_from_labels, save_labels
from idem_yade.particles.particle import ImageParticle
from idem_yade.results import pack as rp
from idem_yade.results.analysis import load_grains
from idem_yade.runner import run_oedometer

#: the short graded pack: 27 grains of ~10 voxels (~90 surface nodes), a weak material so
#: that grains break within a fraction of a percent of strain
GRADED = dict(n_grains=27, grain_voxels=10, uniformity=1.15, porosity=0.45, packing_friction=0.3,
              porosity_tolerance=0.05, strength=20e6, target_strain=0.004, top_velocity=2.0, output_every=250,
              check_every=250, vtk_every=100000, min_fragment_voxels=8)


@pytest.fixture(scope="module")
def graded_pack(tmp_path_factory):
    setup = OedometerSetup(**GRADED)
    path = tmp_path_factory.mktemp("pack") / "pack.h5"
    scene = setup.build()
    save_pack(path, scene)
    return setup, scene, path


@pytest.fixture(scope="module")
def graded_run(graded_pack, tmp_path_factory):
    setup, _, path = graded_pack
    out = tmp_path_factory.mktemp("oedo") / "run"
    run = run_oedometer(setup, out, scene=load_pack(path, setup), progress=False)
    return setup, run, out


# ---------------------------------------------------------------------------------------
# gradings and measures
# ---------------------------------------------------------------------------------------

def test_grading_sizes_follow_the_target_by_mass():
    # a log-normal grading by mass: its d50 and C_u come back within 3 % and 5 % from 400 grains
    d = grading_sizes(400, d50=0.75e-3, uniformity=1.6)
    m = d**3
    assert rp.percentile_size(d, m, 0.5) == pytest.approx(0.75e-3, rel=0.03)
    cu = rp.percentile_size(d, m, 0.6) / rp.percentile_size(d, m, 0.1)
    assert cu == pytest.approx(1.6, rel=0.05)
    # a sieve analysis: the passing percentages are read back at the sieves within 3 points
    sizes, passing = (0.4e-3, 0.6e-3, 0.85e-3, 1.2e-3), (0.0, 30.0, 80.0, 100.0)
    d = grading_sizes(400, sieve_sizes=sizes, sieve_passing=passing)
    from idem_yade.results.analysis import grading_curve

    f = grading_curve(d, d**3, np.array(sizes[1:3]))
    assert f * 100 == pytest.approx(passing[1:3], abs=3.0)


@pytest.mark.parametrize("kw, msg", [
    (dict(d50=0.75e-3, uniformity=0.9), "uniformity"),
    (dict(sieve_sizes=(1e-3, 0.5e-3), sieve_passing=(0, 100)), "increasing"),
    (dict(sieve_sizes=(0.5e-3, 1e-3), sieve_passing=(0, 90)), "rise"),
])
def test_bad_gradings_are_named(kw, msg):
    with pytest.raises(ValueError, match=msg):
        grading_sizes(10, **kw)


def test_void_ratio_inertial_number_and_coordination_helpers():
    assert rp.void_ratio(0.6, 1.0, 1.0) == pytest.approx(0.4 / 0.6)
    assert rp.porosity(0.6, 2.0, 0.5) == pytest.approx(0.4)
    # I = ε̇ d sqrt(ρ/σ): 100 /s, 1 mm, 2650 kg/m³, 1 MPa
    assert rp.inertial_number(100.0, 1e-3, 2650.0, 1e6) == pytest.approx(0.1 * math.sqrt(2650e-6))
    # walls are left out; a pair listed in both orders counts once; rattlers out of the mechanical one
    pairs = [[0, 1], [1, 0], [1, 2], [0, 2], [2, 3], [0, 99]]
    wall = [False, False, False, False, False, True]
    assert coordination_number(pairs, wall, 5) == pytest.approx(2 * 4 / 5)
    assert coordination_number(pairs, wall, 5, mechanical=True) == pytest.approx((2 * 4 - 1) / (5 - 1 - 1))


# ---------------------------------------------------------------------------------------
# labelled images
# ---------------------------------------------------------------------------------------

def test_labelled_image_round_trip_and_each_grain_in_its_imaged_place(tmp_path):
    lab = synthetic_labels(2, grain_voxels=10, seed=3)
    assert set(np.unique(lab).tolist()) == set(range(9))
    for suffix in (".npy", ".tif", ".h5"):
        path = save_labels(tmp_path / f"lab{suffix}", lab)
        assert np.array_equal(load_labels(path), lab)
    h = 50e-6
    placed = particles_from_labels(lab, h, density=2650.0)
    assert [g.label for g in placed] == list(range(1, 9))
    for g in placed:
        # every voxel of the particle, placed at pos with its rotation, is where the image has it
        world = g.pos + g.particle.voxel_centres("body") @ g.rotation.T
        imaged = h * np.argwhere(lab == g.label)
        assert world.shape == imaged.shape
        assert np.abs(np.sort(world, axis=0) - np.sort(imaged, axis=0)).max() < 1e-9 * h
        assert g.particle.mass == pytest.approx(2650.0 * h**3 * np.count_nonzero(lab == g.label), rel=1e-12)


def test_labelled_images_are_checked():
    with pytest.raises(ValueError, match="binary image"):
        label_masks(np.ones((4, 4, 4), dtype=bool))
    with pytest.raises(ValueError, match="negative"):
        label_masks(-np.ones((4, 4, 4), dtype=np.int32))
    with pytest.raises(ValueError, match="no grain"):
        label_masks(np.zeros((4, 4, 4), dtype=np.int32))
    two = np.zeros((10, 10, 10), dtype=np.int32)
    two[1:3, 1:3, 1:3] = 1
    two[6:8, 6:8, 6:8] = 1  # one label, two pieces
    with pytest.raises(ValueError, match="label 1 has 2 separate"):
        label_masks(two)
    assert label_masks(two, largest_component=True)[0].n_voxels == 8


def test_a_pack_from_a_labelled_image_settles_without_overlap_and_compresses(tmp_path):
    lab = synthetic_labels(2, grain_voxels=12, gap_voxels=1, seed=1)
    path = save_labels(tmp_path / "labels.tif", lab)
    setup = OedometerSetup(source="image", labels=str(path), image_voxel_size=0.75e-3 / 12, seating_speed=2.0,
                           target_strain=0.01, top_velocity=2.0, output_every=500, check_every=500,
                           vtk_every=100000, breakage=False)
    scene = setup.build()
    rep = scene.info["packing"]
    assert rep.method == "settling" and rep.n_grains == 8
    assert rep.top_stress == pytest.approx(setup.seating_stress, rel=0.05)
    assert rep.max_overlap < 0.01 * setup.image_voxel_size  # at rest under 20 kPa: far below a voxel
    # the grains keep their labels
    labels = sorted(b.meta["label"] for b in scene.bodies.values())
    assert labels == list(range(1, 9))
    Engine(scene)  # a fresh engine start finds no overlap above its tolerance
    run = run_oedometer(setup, tmp_path / "run", scene=scene, progress=False)
    last = run.rows[-1]
    assert last["axial_strain"] == pytest.approx(0.01, abs=1e-4)
    # the columns of grains are loaded (8 grains: they may give way again before the end)
    assert max(r["sigma_v"] for r in run.rows) > 10 * setup.seating_stress
    assert last["void_ratio"] < run.rows[0]["void_ratio"]


def test_overlapping_grains_in_place_are_refused():
    p = ImageParticle.from_mask(grains.sphere(10), 50e-6, density=2650.0)
    scene = Scene()
    scene.add_body(p, (0.3e-3, 0.3e-3, 0.3e-3))
    scene.add_body(p, (0.5e-3, 0.3e-3, 0.3e-3))  # 0.2 mm apart, 0.5 mm across
    from idem_yade.experiments.packing import _box_walls

    _box_walls(scene, 1e-3, 0.6e-3, 0.6e-3)
    with pytest.raises(ValueError, match="initial overlaps"):
        settle_box(scene)


# ---------------------------------------------------------------------------------------
# packing from a grading
# ---------------------------------------------------------------------------------------

def test_scaled_particle_is_the_image_on_larger_voxels():
    p = ImageParticle.from_mask(grains.angular_grain(12, seed=2), 60e-6, density=2650.0)
    q = scaled_particle(p, 1.5)
    r = ImageParticle.from_mask(grains.angular_grain(12, seed=2), 90e-6, density=2650.0)
    # the same image built on 1.5× larger voxels: the same volume, mass, inertia, field
    for name in ("volume", "mass", "bounding_radius", "equivalent_diameter"):
        assert getattr(q, name) == pytest.approx(getattr(r, name), rel=1e-12)
    for name in ("field", "inertia", "centroid", "field_origin"):
        assert np.allclose(getattr(q, name), getattr(r, name), rtol=1e-12, atol=1e-18)
    # the nodes are the original's scaled (the rebuilt grain thins its own vertices: the
    # same ones up to round-off at the thinning cells' faces)
    assert np.array_equal(q.nodes, 1.5 * p.nodes)
    assert abs(r.n_nodes - q.n_nodes) <= 0.05 * q.n_nodes


def test_a_graded_pack_has_no_overlaps_and_reports_its_porosity(graded_pack):
    setup, scene, _ = graded_pack
    rep = scene.info["packing"]
    assert rep.method == "radius_expansion" and rep.n_grains == 27
    assert 0.0 < rep.initial_scale < 1.0  # it started from a loose lattice of shrunk grains
    # the porosity reported is that of the box: 1 - V_s / (A H), from the walls themselves
    top, bottom = scene.top_wall, scene.bottom_wall
    h = scene.walls[top].point[2] - scene.walls[bottom].point[2]
    xs = sorted(w.point[0] for w in scene.walls.values() if abs(w.normal[0]) > 0.5)
    ys = sorted(w.point[1] for w in scene.walls.values() if abs(w.normal[1]) > 0.5)
    v_s = sum(b.particle.volume for b in scene.bodies.values())
    assert rep.porosity == pytest.approx(1.0 - v_s / ((xs[1] - xs[0]) * (ys[1] - ys[0]) * h), rel=1e-9)
    assert abs(rep.porosity - setup.porosity) <= setup.porosity_tolerance
    assert rep.coordination_number > 0.0 and rep.mechanical_coordination_number >= rep.coordination_number
    assert rep.top_stress == pytest.approx(setup.seating_stress, rel=0.05)
    assert rep.max_overlap < 0.01 * setup.voxel_size
    # at rest, and a fresh engine start (tolerance 1 % of a voxel) finds no overlap
    assert all(np.all(b.vel == 0.0) for b in scene.bodies.values())
    Engine(scene)
    # every grain is inside the box
    for b in scene.bodies.values():
        nodes = b.nodes_world()
        for w in scene.walls.values():
            assert np.min((nodes - w.point) @ w.normal) > -0.01 * setup.voxel_size


def test_pack_file_round_trip(graded_pack):
    setup, scene, path = graded_pack
    again = load_pack(path, setup)
    assert sorted(again.bodies) == sorted(scene.bodies) and sorted(again.walls) == sorted(scene.walls)
    assert (again.top_wall, again.bottom_wall) == (scene.top_wall, scene.bottom_wall)
    for i, b in scene.bodies.items():
        c = again.bodies[i]
        assert c.particle.mass == b.particle.mass
        assert np.array_equal(c.particle.nodes, b.particle.nodes)
        assert np.array_equal(c.pos, b.pos)
        assert np.abs(c.quat - b.quat).max() < 1e-15  # a body normalises its quaternion again
        assert c.meta == b.meta
    assert again.info["packing"] == scene.info["packing"]


# ---------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------

def test_compression_to_the_target_strain_with_breakage(graded_run):
    setup, run, out = graded_run
    rows = run.rows
    strain = np.array([r["axial_strain"] for r in rows])
    # strain control: the top wall at top_velocity reaches the target strain exactly (one step)
    assert strain[-1] == pytest.approx(setup.target_strain, abs=setup.top_velocity * setup.dt / rows[0]["height"])
    speed = np.array([r["top_velocity"] for r in rows[1:]])
    assert np.allclose(speed, setup.top_velocity, rtol=1e-12)
    e = np.array([r["void_ratio"] for r in rows])
    assert np.all(np.diff(e) < 0.0)  # the sample only gets denser
    assert run.sim.events, "no grain broke: the test's strength is too high for its strain"
    br = np.array([r["relative_breakage"] for r in rows])
    first = min(ev.step for ev in run.sim.events)
    steps = np.array([r["step"] for r in rows])
    assert np.all(br[steps <= first] == 0.0)  # B_r is zero until the first breakage
    assert br[-1] > 0.0  # and rises once grains break
    assert np.all(np.diff(br) >= -1e-12)  # it never falls (no grain heals)
    i_n = np.array([r["inertial_number"] for r in rows[1:]])
    sv = np.array([r["sigma_v"] for r in rows[1:]])
    # finite and positive under load; infinite at a row where the top wall has lost its contacts
    # (a breakage or a column giving way just below it), as results.pack.inertial_number
    # documents. How many rows that is depends on the trajectory of this loose 27-grain pack
    # (mechanical coordination 2): the top wall carried 18, 6 and 12 of the 18 rows on main f8b713a
    # with orientation seeds 0, 1 and 2, and 11, 12 and 6 with issue 27's contacts.
    # The first row (250 steps in, before the top wall can have lost its grains) is loaded on all
    # six, and at least 6 rows are.
    assert sv[0] > 0.0 and (sv > 0.0).sum() >= 3
    assert np.all(np.isfinite(i_n[sv > 0.0]) & (i_n[sv > 0.0] > 0.0)) and np.all(np.isinf(i_n[sv <= 0.0]))
    kw = np.array([r["kinetic_to_work"] for r in rows])
    ke = np.array([r["kinetic_energy"] for r in rows])
    work = np.array([r["wall_work"] for r in rows])
    assert np.allclose(kw[work > 0], ke[work > 0] / work[work > 0], rtol=1e-12)
    # before any breakage the grains cannot move with more energy than the walls put in.
    # The rows up to the first breakage's step are before it (a check step's row is
    # recorded before the check); there is at least one loaded one on any trajectory: the
    # first check's (check_every = output_every), with the pack under the top wall from step 1
    before = (steps <= first) & (work > 0)
    assert before.sum() >= 1 and np.all(kw[before] < 1.0)


def test_grains_and_fines_are_the_initial_mass_exactly(graded_run):
    setup, run, out = graded_run
    g = load_grains(out)
    with h5py.File(out / "timeseries.h5", "r") as f:
        oe = {k: f["oedometer"][k][()] for k in ("step", "mass_fines", "mass_initial", "mass_grains")}
    m0 = oe["mass_initial"][0]
    for k, step in enumerate(oe["step"]):
        grains_mass = g["mass"][g["step"] == step].sum()
        assert grains_mass + oe["mass_fines"][k] == pytest.approx(m0, rel=1e-12, abs=0.0)
        assert oe["mass_grains"][k] == pytest.approx(grains_mass, rel=1e-12)


def test_the_oedometer_table_is_in_the_time_series(graded_run):
    from idem_yade.experiments.loading import GRADING_SIZES, OEDOMETER_COLUMNS

    setup, run, out = graded_run
    with h5py.File(out / "timeseries.h5", "r") as f:
        assert set(f["oedometer"]) == set(OEDOMETER_COLUMNS)
        assert np.array_equal(f["oedometer"]["step"][()], f["series"]["step"][()])
        assert f["oedometer"]["grading"].shape == (f["series"]["step"].shape[0], GRADING_SIZES)
        assert f.attrs["oedometer_grading_sizes"].shape == (GRADING_SIZES,)
        # every column has its units (issue 25)
        from idem_yade.experiments.loading import OEDOMETER_UNITS

        assert {k: f["oedometer"][k].attrs["units"] for k in f["oedometer"]} == OEDOMETER_UNITS


def test_stress_control_servo_holds_each_stage_then_unloads(graded_pack, tmp_path):
    setup, _, path = graded_pack
    s = OedometerSetup(**dict(GRADED, loading="stress", stress_stages=(0.2e6, 0.6e6, 0.3e6), breakage=False,
                              stage_steps=6000, top_velocity=1.0))
    run = run_oedometer(s, tmp_path / "stress", scene=load_pack(path, s), progress=False)
    assert len(run.stage_ends) == 3
    rows = run.rows
    for k, (stage, end) in enumerate(zip(s.stages()[:2], run.stage_ends)):
        steps = rows[end]["step"] - rows[run.stage_ends[k - 1] if k else 0]["step"]
        assert steps <= stage.max_steps
        if steps < stage.max_steps:
            # a loading stage that ends before its budget ends calm on its target within its
            # tolerance (twice: the stage's check and the row are one step apart)
            assert rows[end]["sigma_v"] == pytest.approx(stage.stress, rel=2 * stage.tolerance)
        else:
            # one that runs out of steps has a pack that creeps under the target: the servo's
            # speed is proportional to the force error, so the stress holds below the target
            # while the wall follows the creep into the grains. Whether this loose 27-grain pack
            # creeps at 0.2 MPa is its trajectory's: on main f8b713a the packs of orientation
            # seeds 0-3 reach the first stage in 1,499-4,249 steps, seed 4's holds 186 kPa
            # (7 % under) for the whole 6,000 and the second stage 583 kPa (3 %); with issue
            # 27's contacts seed 0's holds 186 kPa, seeds 1 and 2 reach it in 2,499; with the engine's
            # orientations kept to the bit at a repack (the YADE/standalone identity), 177 kPa (11.5 %
            # under). The deficit is the creep rate over the servo's gain, a property of the pack's
            # trajectory, not of the servo: bounded at 20 % (0.88-0.93 of the target seen).
            assert 0.8 * stage.stress < rows[end]["sigma_v"] < stage.stress
            assert rows[end]["top_velocity"] > 0.0  # still pressing (the servo law: into the grains below)
    strain = [rows[end]["axial_strain"] for end in run.stage_ends]
    assert strain[1] > strain[0] > 0.0  # loading compresses
    # unloading: the servo moves the top wall back (away from the grains: less strain at
    # the end than at the peak), and the stress comes down to within 10 % of the target
    # (27 grains, three across, creep a little under it, held by the walls' friction).
    # Each unloading row's wall speed has the sign of the stress error (the servo law:
    # into the grains below the target, out above it) -- whichever row comes first: the
    # stress may already be at the target one output interval into the stage
    assert strain[2] < strain[1]
    unload = rows[run.stage_ends[1] + 1: run.stage_ends[2] + 1]
    assert unload
    for r in unload:
        err = 0.3e6 - r["sigma_v"]
        if abs(err) > 1e-9 * 0.3e6:
            assert np.sign(r["top_velocity"]) == np.sign(err), (r["step"], r["sigma_v"], r["top_velocity"])
    assert rows[run.stage_ends[2]]["sigma_v"] == pytest.approx(0.3e6, rel=0.1)
    assert s.stages()[2].label.startswith("unloading")


def test_servo_wall_reaches_its_target_force_on_one_grain():
    # a sphere between two plates; the top plate servo-controlled to 0.5 N: the force settles
    # on 0.5 N within 1 %, and the grain's weight is negligible beside it
    p = ImageParticle.from_mask(grains.sphere(16), 0.75e-3 / 16, density=2650.0)
    scene = Scene(gravity=(0.0, 0.0, -9.81), damping=0.5)
    z0 = -p.nodes[:, 2].min() + 1e-8  # resting on the base
    scene.add_body(p, (0.0, 0.0, z0))
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), role="bottom")
    top = scene.add_wall((0.0, 0.0, z0 + p.nodes[:, 2].max() + 4e-6), (0.0, 0.0, -1.0), role="top").id
    engine = Engine(scene)
    servo = engine.set_wall_target(top, 0.5, max_speed=0.5)
    assert isinstance(servo, WallServo) and engine.wall_target(top) is servo
    engine.step(30000)
    f = -engine.wall_force[engine._wall_row(top)] @ scene.walls[top].normal
    assert f == pytest.approx(0.5, rel=0.01)
    assert engine.wall_work[engine._wall_row(top)] > 0.0
    engine.set_wall_velocity(top, (0.0, 0.0, 0.0))  # ends the servo
    assert engine.wall_target(top) is None


def test_the_loading_wall_is_named_not_guessed():
    p = ImageParticle.from_mask(grains.sphere(10), 50e-6, density=2650.0)
    scene = Scene()
    scene.add_body(p, (0.0, 0.0, 0.3e-3))
    w0 = scene.add_wall((0.0, 0.0, 0.6e-3), (0.0, 0.0, -1.0), role="top")  # the top wall first
    w1 = scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), role="bottom")
    host = StandaloneHost(scene)
    assert (host.top_wall, host.bottom_wall) == (w0.id, w1.id)
    # a scene that names none keeps the old rule (second and first wall in id order)
    legacy = Scene()
    legacy.add_body(p, (0.0, 0.0, 0.3e-3))
    a = legacy.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    b = legacy.add_wall((0.0, 0.0, 0.6e-3), (0.0, 0.0, -1.0))
    host = StandaloneHost(legacy)
    assert (host.top_wall, host.bottom_wall) == (b.id, a.id)
    with pytest.raises(ValueError, match="role"):
        legacy.add_wall((0, 0, 1e-3), (0, 0, -1), role="lid")


# ---------------------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("params, msg", [
    ({"source": "ct"}, "source"),
    ({"porosity": "1.2"}, "porosity"),
    ({"source": "image"}, "labels"),
    ({"source": "image", "labels": "x.tif"}, "image_voxel_size"),
    ({"loading": "stress", "stress_stages": "0 1e6"}, "stress_stages"),
    ({"grain_voxels": "6"}, "grain_voxels"),
    ({"uniformity": "3", "grain_voxels": "10"}, None),
])
def test_oedometer_parameters_are_checked(params, msg):
    if msg is None:  # a grading too wide for the resolution is refused when the grains are made
        s = setup_from_dict("oedometer", params)
        with pytest.raises(ValueError, match="voxels across"):
            s.initial_grains()
        return
    with pytest.raises(ValueError, match=msg):
        setup_from_dict("oedometer", params)


def test_stages_of_each_loading():
    s = OedometerSetup(unload=True)
    comp, unl = s.stages()
    assert comp.kind == "strain" and comp.velocity == s.top_velocity and comp.until_strain == s.target_strain
    assert unl.velocity == -s.top_velocity and unl.until_stress == s.unload_stress
    s = OedometerSetup(loading="stress", stress_stages=(1e6, 4e6, 2e6))
    assert [st.label for st in s.stages()] == ["loading 1 MPa", "loading 4 MPa", "unloading 2 MPa"]
    with pytest.raises(ValueError, match="until_strain"):
        Stage("strain", velocity=1.0)


# ---------------------------------------------------------------------------------------
# threads
# ---------------------------------------------------------------------------------------

def test_the_series_are_the_same_on_one_and_two_threads(graded_pack, tmp_path, monkeypatch):
    import numba

    from idem_yade.mechanics import contact

    # the threaded contact kernel even for 27 grains (its threshold is for speed, not
    # results); the integrator is serial (it sums the energy terms in body order)
    monkeypatch.setattr(contact, "PARALLEL_PAIRS", 0)
    setup, _, path = graded_pack
    s = OedometerSetup(**dict(GRADED, target_strain=0.0012, top_velocity=4.0, strength=10e6))
    # two numba threads even on one CPU: tests/conftest.py makes numba's pool at least two large
    assert numba.config.NUMBA_NUM_THREADS >= 2, "numba's pool has one thread: set NUMBA_NUM_THREADS=2"
    before = numba.get_num_threads()
    out = {}
    try:
        for n in (1, 2):
            numba.set_num_threads(n)
            run = run_oedometer(s, tmp_path / f"threads{n}", scene=load_pack(path, s), progress=False)
            assert run.sim.events, "no breakage in the run: it would not test the breakage's replacement"
            with h5py.File(tmp_path / f"threads{n}" / "timeseries.h5", "r") as f:
                out[n] = {f"{g}/{k}": f[g][k][()] for g in ("series", "oedometer", "grains", "contacts")
                          for k in f[g]}
    finally:
        numba.set_num_threads(before)
    assert out[1].keys() == out[2].keys()
    for key in out[1]:
        assert np.array_equal(out[1][key], out[2][key], equal_nan=True), key


def test_all_grains_stresses_at_once_match_each_grains_own(graded_pack):
    # the breakage check's screen: every grain's stress (Eq. 10) from the contact records in
    # one pass equals the stress of its node forces, grain by grain (to round-off)
    from idem_yade.breakage.stress import stress_tensor

    setup, _, path = graded_pack
    scene = load_pack(path, setup)
    engine = Engine(scene)
    engine.set_wall_velocity(scene.top_wall, (0.0, 0.0, -2.0))
    engine.step(400)
    engine.step(1, want_details=True)
    res = engine.last_contacts
    ids = [int(i) for i in res.ids]
    pos = np.array([engine.pos[list(engine.ids).index(i)] for i in ids])
    vol = np.array([scene.bodies[i].particle.volume for i in ids])
    sig = res.stress_tensors(pos, vol)
    loaded = 0
    for k, i in enumerate(ids):
        nf = res.node_forces(i)
        ref = stress_tensor(nf.point, nf.force, pos[k], vol[k]) if nf.n else np.zeros((3, 3))
        scale = max(np.abs(ref).max(), 1.0)
        assert np.abs(sig[k] - ref).max() <= 1e-10 * scale
        loaded += nf.n > 0
    assert loaded >= 5  # enough grains carry load for the comparison to mean something


def test_two_grains_broken_at_one_check_update_the_contacts_incrementally(graded_pack):
    # two breakages at one check: the pair list is updated around the fragments instead of
    # rebuilt, and the run goes on as with a rebuild: the same forces, histories included
    from idem_yade.runner import Simulation, breakage_config

    setup, _, path = graded_pack
    forces = {}
    for incremental in (True, False):
        scene = load_pack(path, setup)
        host = StandaloneHost(scene)
        model = host.engine.model
        model.incremental_updates = incremental
        host.set_wall_velocity(scene.top_wall, (0.0, 0.0, -2.0))
        host.advance(600, want_details=True)
        res = host.contacts()
        loaded = sorted((res.patches(v.id).n, v.id) for v in host.bodies())[-4:]
        for _, i in loaded:
            scene.bodies[i].meta["strength"] = 1.0  # the most loaded grains break at the next check
        sim = Simulation(host, 0, config=breakage_config(setup, strength=1e12))
        rebuilds, updates = model.n_rebuilds, model.n_updates
        events = sim.check_breakage()
        assert len(events) >= 2
        if incremental:  # updated at each breakage, before the step after it
            assert model.n_updates == updates + len(events) and model._pending is None
        host.advance(200, want_details=True)
        if incremental:
            assert model.n_updates == updates + len(events) and model.n_rebuilds == rebuilds  # in place, not rebuilt
        else:
            assert model.n_updates == updates and model.n_rebuilds > rebuilds
        forces[incremental] = dict(zip(host.engine.ids.tolist(), host.contacts().force))
    assert forces[True].keys() == forces[False].keys()
    scale = max(np.abs(f).max() for f in forces[False].values())
    for i, f in forces[False].items():
        # the same springs, summed in another order of pairs
        assert np.abs(forces[True][i] - f).max() <= 1e-9 * scale, i


# ---------------------------------------------------------------------------------------
# the command and the YADE script
# ---------------------------------------------------------------------------------------

def test_cli_runs_an_oedometer_from_a_pack_file_and_plots_it(graded_pack, tmp_path):
    from idem_yade.cli import main
    from idem_yade.results.pack_plots import OEDOMETER_PLOTS

    _, _, path = graded_pack
    out = tmp_path / "cli"
    code = main(["run", "oedometer", "--out", str(out), "--param", "n_grains", "27", "--param", "grain_voxels", "10",
                 "--param", "uniformity", "1.15", "--param", "pack_file", str(path), "--param", "target_strain",
                 "0.001", "--param", "output_every", "250", "--param", "breakage", "0"])
    assert code == 0
    for name in OEDOMETER_PLOTS:
        assert (out / "plots" / name).stat().st_size > 10_000
    t, attrs = rp.load_oedometer(out)
    assert t["axial_strain"][-1] == pytest.approx(0.001, abs=1e-5)
    assert attrs["stage_labels"] == ["compression"]


def test_the_yade_script_compresses_the_same_pack(graded_pack, tmp_path):
    import os
    import subprocess
    from pathlib import Path

    _, _, path = graded_pack
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    proc = subprocess.run(
        ["yade", "-n", "-x", str(root / "yade_scripts" / "oedometer.py"), "n_grains=27", "grain_voxels=10",
         "uniformity=1.15", f"pack_file={path}", "target_strain=0.001", "output_every=250", "breakage=0",
         "vtk_every=100000", f"out={tmp_path / 'y'}"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    t, attrs = rp.load_oedometer(tmp_path / "y")
    assert t["axial_strain"][-1] == pytest.approx(0.001, abs=1e-5)
    assert t["sigma_v"].max() > 10 * 20e3  # the pack is loaded in YADE too
    with h5py.File(tmp_path / "y" / "timeseries.h5", "r") as f:
        assert "yade" in f.attrs["params"]


def test_the_yade_script_with_engine_motion_is_the_standalone_run(graded_pack, tmp_path):
    """``oedometer.py motion=engine mirror_every=5`` (our integrator moves the grains inside YADE) on the 27-grain
    pack, with breakage, and the standalone engine on the same pack: the same time series bit for bit (the
    oedometer table, the grains, the walls, the events; ``compare_runs`` at rtol 0). Both do the same
    floating-point operations: the same kernels, the same clock (``O.time += O.dt`` is the standalone
    ``time += dt``, and a run that is not resumed has no offset), the same landing of the steps. The one
    difference there was (main at 1487dcb: 1.2e-16 in two grains' orientations at the first breakage, step
    500, grown by the chaotic trajectory to 1.25e-7 in the contact forces at the end) was the standalone
    engine renormalising its own quaternions at the repack of a breakage, which the YADE host, reading its
    rows back exactly, did not: ``Engine._pack`` now keeps a row unit to round-off as it is."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "tools"))
    try:
        import compare_runs
    finally:
        sys.path.remove(str(root / "tools"))
    setup, _, path = graded_pack
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    args = ["n_grains=27", "grain_voxels=10", "uniformity=1.15", f"pack_file={path}", "target_strain=0.002",
            "output_every=250", "check_every=250", "strength=20e6", "min_fragment_voxels=8", "vtk_every=100000"]
    proc = subprocess.run(
        ["yade", "-n", "-x", str(root / "yade_scripts" / "oedometer.py"), *args, "motion=engine", "mirror_every=5",
         "shape=none", f"out={tmp_path / 'y'}"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    proc = subprocess.run(
        [sys.executable, "-m", "idem_yade", "run", "oedometer", "--out", str(tmp_path / "s"),
         *[a for kv in args for a in ("--param", *kv.split("=", 1))]],
        cwd=root, env=env, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    t, _ = rp.load_oedometer(tmp_path / "y")
    assert t["axial_strain"][-1] == pytest.approx(0.002, abs=1e-5) and t["sigma_v"].max() > 10 * 20e3
    from idem_yade.results.analysis import load_events

    assert load_events(tmp_path / "y")["step"].size >= 1  # grains broke in the run compared
    diffs, n = compare_runs.compare(tmp_path / "y", tmp_path / "s", rtol=0.0)
    assert n > 60 and diffs == [], diffs
    ev_y, ev_s = load_events(tmp_path / "y"), load_events(tmp_path / "s")
    assert ev_y["step"].tolist() == ev_s["step"].tolist()  # the same breakages at the same steps


def test_bilinear_yield_finds_the_corner_of_two_straight_branches():
    # a log-linear curve that changes slope at 10 MPa, and one that turns vertical there (a
    # crushing pack's envelope): the corner at 10 MPa within round-off, with the slopes
    s = np.logspace(5, 8, 30)
    e = np.where(s < 1e7, 0.74 - 0.01 * np.log10(s / 1e5), 0.72 - 0.2 * np.log10(s / 1e7))
    sy, s1, s2 = rp.bilinear_yield(s, e)
    assert sy == pytest.approx(1e7, rel=1e-9)
    assert s1 == pytest.approx(-0.01 / math.log(10), rel=1e-9) and s2 == pytest.approx(-0.2 / math.log(10), rel=1e-9)
    s = np.r_[np.logspace(4, 7, 10), np.full(10, 1e7)]
    e = np.r_[np.linspace(0.74, 0.735, 10), np.linspace(0.734, 0.70, 10)]
    assert rp.bilinear_yield(s, e)[0] == pytest.approx(1e7, rel=1e-9)


def test_readme_ct_image_example_runs(tmp_path, monkeypatch):
    # the docs' worked example of the CT-image path (docs/oedometer.md, once the README's),
    # as written (docs that lie are a bug)
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "oedometer.md").read_text()
    code = re.search(r"## Your own CT image\n.*?```python\n(.*?)```", text, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    env = {}
    exec(compile(code, "docs/oedometer.md", "exec"), env)  # noqa: S102 - our own docs
    run = env["run"]
    assert run.packing.method == "settling" and run.packing.n_grains == 8
    assert run.rows[-1]["axial_strain"] == pytest.approx(0.002, abs=1e-5)


# ---------------------------------------------------------------------------------------
# checkpoints: an interrupted loading programme resumes where it stopped
# ---------------------------------------------------------------------------------------


def test_an_oedometer_killed_after_a_checkpoint_resumes_bit_for_bit(graded_pack, tmp_path):
    """Compression with breakage, then unloading (two stages): the run fails right after its
    checkpoint in the middle of the compression; resumed, its time series (every table,
    the ``oedometer`` one included) equals the uninterrupted run's, dataset by dataset."""
    import sys
    from pathlib import Path

    from idem_yade.runner import resume

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import compare_runs

    _, _, path = graded_pack
    s = OedometerSetup(**dict(GRADED, target_strain=0.003, top_velocity=4.0, strength=10e6, unload=True,
                              unload_stress=0.5e6))
    whole = run_oedometer(s, tmp_path / "whole", scene=load_pack(path, s), progress=False)
    assert whole.sim.events and len(whole.stage_ends) == 2  # breakage, and both stages ran
    kill_at = whole.sim.events[0].step + 250  # past the first breakage, inside the compression
    assert kill_at + 500 < whole.rows[whole.stage_ends[0]]["step"]

    class Killed(RuntimeError):
        pass

    def on_checkpoint(step, p):
        if step >= kill_at:
            raise Killed(f"a crash after the checkpoint at step {step}")

    with pytest.raises(Killed):
        run_oedometer(s, tmp_path / "killed", scene=load_pack(path, s), progress=False, checkpoint_every=250,
                      checkpoint_seconds=None, on_checkpoint=on_checkpoint)
    with h5py.File(tmp_path / "killed" / "checkpoint.h5", "r") as f:
        assert kill_at <= f.attrs["step"] < kill_at + 500
    run = resume(tmp_path / "killed", progress=False)
    assert len(run.rows) == len(whole.rows) and run.stage_ends == whole.stage_ends
    diffs, n = compare_runs.compare(tmp_path / "whole", tmp_path / "killed")
    assert n > 60 and diffs == []
    with pytest.raises(ValueError, match="complete"):
        resume(tmp_path / "killed", progress=False)


def test_a_yade_hosted_oedometer_killed_after_a_checkpoint_resumes_to_round_off(graded_pack, tmp_path):
    """The same through YADE (``yade_scripts/oedometer.py``): SIGKILL right after a checkpoint
    inside the compression, then ``resume=1``; the series equal the uninterrupted run's to
    round-off (YADE's ``O.time`` cannot be set, so the time columns differ at ~1e-13, and the
    steps shortened to land on the checks' and rows' times in simulated time, issue 22, take that
    into the forces: measured 3e-12 relative), and the same breakages at the same steps."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "tools"))
    import compare_runs

    _, _, path = graded_pack
    params = dict(GRADED, pack_file=path, target_strain=0.003, top_velocity=4.0, strength=10e6, unload=1,
                  unload_stress=0.5e6, shape="none", checkpoint_every=250, progress_seconds=0)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)

    def run(kill_at, out, *extra):
        cmd = ["yade", "-n", "-x", str(root / "tests" / "run_and_kill.py"), "yade", str(kill_at), str(out),
               "experiment=oedometer"] + [f"{k}={v}" for k, v in params.items()] + list(extra)
        return subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)

    proc = run(-1, tmp_path / "whole")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    with h5py.File(tmp_path / "whole" / "timeseries.h5", "r") as f:
        first = int(f["events/step"][0])  # a breakage before the kill
        ends = f.attrs["oedometer_stage_ends"]
        compression_end = int(f["oedometer/step"][ends[0]])
    kill_at = first + 250
    assert kill_at + 500 < compression_end
    proc = run(kill_at, tmp_path / "killed")
    assert proc.returncode == -signal.SIGKILL, proc.stdout[-3000:] + proc.stderr[-3000:]
    proc = subprocess.run(["yade", "-n", "-x", str(root / "yade_scripts" / "oedometer.py"), f"out={tmp_path / 'killed'}",
                           "resume=1", "shape=none"], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "resuming" in proc.stdout and "stage 1 of 2" in proc.stdout
    diffs, n = compare_runs.compare(tmp_path / "whole", tmp_path / "killed", rtol=1e-9)
    assert n > 60 and diffs == [], diffs
    from idem_yade.results.analysis import load_events

    assert load_events(tmp_path / "killed")["step"].tolist() == load_events(tmp_path / "whole")["step"].tolist()


# ---------------------------------------------------------------------------------------
# the packing's own checkpoints
# ---------------------------------------------------------------------------------------

SMALL_PACK = dict(n_grains=8, grain_voxels=10, uniformity=1.15, porosity=0.45, packing_friction=0.3,
                  porosity_tolerance=0.05, min_fragment_voxels=8)


@pytest.fixture(scope="module")
def small_pack():
    """8 graded grains packed in one go, without checkpoints."""
    return OedometerSetup(**SMALL_PACK).build()


class _Stop(Exception):
    pass


@pytest.mark.parametrize("phase", ["expand", "rest", "unload"])
def test_an_interrupted_packing_resumes_bit_for_bit(small_pack, tmp_path, monkeypatch, phase):
    """A run's packing with ``pack_file`` (``build_scene``) writes its progress to ``<pack_file>.partial.h5``;
    stopped right after a
    checkpoint in the growth of the grains, in their settling at full size or in the unloading to the real
    law, and built again, it resumes there: the same pack, bit for bit, as one packed in one go (grains,
    walls, the report's porosity and steps); the partial file is gone once the pack is saved."""
    from idem_yade.experiments import packing

    monkeypatch.setattr(packing, "CHECKPOINT_SECONDS", 0.0)  # a checkpoint after every chunk
    seen = []

    def stop(v):
        seen.append(v["phase"])
        if seen.count(phase) == 2:
            raise _Stop(v["steps"])

    monkeypatch.setattr(packing, "_AFTER_CHECKPOINT", stop)
    from idem_yade.runner import build_scene

    setup = OedometerSetup(**SMALL_PACK, pack_file=str(tmp_path / "pack.h5"))
    with pytest.raises(_Stop) as stopped:
        build_scene(setup)
    steps_at_stop = stopped.value.args[0]
    partial = Path(setup.packing_checkpoint())
    assert partial.is_file() and not (tmp_path / "pack.h5").exists()
    after = []
    monkeypatch.setattr(packing, "_AFTER_CHECKPOINT", lambda v: after.append(v["steps"]))
    scene = build_scene(setup)
    assert after and after[0] >= steps_at_stop > 0  # it went on from the checkpoint, not from the start
    assert not partial.exists() and (tmp_path / "pack.h5").is_file()
    a, b = small_pack, scene
    assert list(a.bodies) == list(b.bodies) and list(a.walls) == list(b.walls)
    for x, y in zip(a.bodies.values(), b.bodies.values()):
        for name in ("pos", "quat", "vel", "angvel"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name), err_msg=name)
        assert x.particle.voxel_size == y.particle.voxel_size
    for x, y in zip(a.walls.values(), b.walls.values()):
        np.testing.assert_array_equal(x.point, y.point)
    ra, rb = a.info["packing"], b.info["packing"]
    assert (ra.porosity, ra.steps, ra.coordination_number) == (rb.porosity, rb.steps, rb.coordination_number)


def test_a_packing_checkpoint_of_other_grains_is_refused(tmp_path, monkeypatch):
    from idem_yade.experiments import packing
    from idem_yade.runner import build_scene

    monkeypatch.setattr(packing, "CHECKPOINT_SECONDS", 0.0)

    def stop(v):
        raise _Stop()

    monkeypatch.setattr(packing, "_AFTER_CHECKPOINT", stop)
    setup = OedometerSetup(**SMALL_PACK, pack_file=str(tmp_path / "pack.h5"))
    with pytest.raises(_Stop):
        build_scene(setup)
    monkeypatch.setattr(packing, "_AFTER_CHECKPOINT", None)
    other = OedometerSetup(**dict(SMALL_PACK, porosity=0.47), pack_file=str(tmp_path / "pack.h5"))
    with pytest.raises(ValueError, match="pack.h5.partial.h5 is the checkpoint of another packing"):
        build_scene(other)
