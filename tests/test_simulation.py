"""The paper's experiments end to end, short versions (issue: breakage in the simulation).

Coarse grains (20–24 voxels across) and a few tens of thousands of steps: breakage must
happen, mass must be conserved at every recorded step, the outputs must open in h5py and
meshio, and the plots must be written. The full runs are benchmarks
(benchmarks/bench_three_particle.py) and the README's main command.
"""

import glob
import os
import shutil
import subprocess
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest

from idem_yade.results import analysis
from idem_yade.experiments.setups import SingleSphereSetup, ThreeParticleSetup, setup_from_dict
from idem_yade.hosts.standalone import StandaloneHost
from idem_yade.runner import Simulation, breakage_config, run_standalone

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sphere_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sphere") / "run"
    setup = SingleSphereSetup(grain_voxels=24, output_every=500, vtk_every=10000)
    sim = run_standalone(setup, out, progress=False, n_steps=30000)
    return setup, sim, out


def test_single_sphere_splits_along_the_loading_axis_then_breaks_again(sphere_run):
    setup, sim, out = sphere_run
    assert len(sim.events) >= 2
    first = sim.events[0]
    assert first.parent == 0 and first.mechanism == "splitting" and len(first.fragments) == 2
    a, b = first.result.fragments
    # the halves sit side by side: the fracture plane contains the loading (z) axis
    d = a.pos - b.pos
    assert abs(d[2]) < 0.1 * np.linalg.norm(d[:2])
    assert min(a.mass, b.mass) / max(a.mass, b.mass) > 0.6
    # later pieces break again: more than two grains
    ts = analysis.load_timeseries(out)
    assert ts["grain_count"][-1] > 2
    # sub-grains are stronger (Weibull, Eq. 16)
    assert a.strength > setup.strength and b.strength > setup.strength


def test_mass_is_conserved_at_every_recorded_step(sphere_run):
    """Grains + fines = the initial mass, to 1e-12, at every row (the default ``fines="vanish"``: the fines
    are what left the mechanics; tests/test_fine_bodies.py runs ``fines="bodies"``)."""
    _, sim, out = sphere_run
    ts = analysis.load_timeseries(out)
    m = ts["mass_total"] + ts["fines_mass"]
    assert m.size > 10
    np.testing.assert_allclose(m, m[0], rtol=1e-12, atol=0)
    assert np.abs(ts["mass_balance"]).max() <= 1e-12
    assert ts["fines_mass"][-1] == pytest.approx(sim.fines.mass, rel=1e-15)
    events = analysis.load_events(out)
    grains = analysis.load_grains(out)
    assert events["parent"].size >= 2
    # the fines of the events are the fines record, and no event made fine bodies
    assert np.sum(events["fines_mass"]) == pytest.approx(sim.fines.mass, rel=1e-12)
    assert all(not ev.fine_bodies for ev in sim.events)
    # each event's fragment masses and fines add up to its parent's mass: the parent's recorded mass, or
    # (a fragment that broke again before the next output row) the mass its own breakage event gave it
    mass_of = dict(zip(grains["id"].tolist(), grains["mass"].tolist()))
    for frags, masses in zip(events["fragments"], events["masses"]):
        mass_of.update(zip(frags.tolist(), masses.tolist()))
    for parent, masses, fines in zip(events["parent"], events["masses"], events["fines_mass"]):
        parent_mass = mass_of[int(parent)]
        assert abs(np.sum(masses) + fines - parent_mass) <= 1e-12 * parent_mass
    assert sum(int(p) in set(grains["id"].tolist()) for p in events["parent"]) >= 1


def test_outputs_open_in_h5py_meshio_and_plots_are_written(sphere_run):
    _, sim, out = sphere_run
    n_rows = analysis.load_timeseries(out)["step"].size
    with h5py.File(out / "timeseries.h5", "r") as f:
        assert "series" in f and f["series"]["step"].shape[0] == n_rows
    vtus = sorted(glob.glob(str(out / "vtk" / "grains_*.vtu")))
    assert len(vtus) >= 2
    last = meshio.read(vtus[-1])
    assert last.points.shape[1] == 3 and any(c.type == "triangle" for c in last.cells)
    assert (out / "vtk" / "grains.pvd").read_text().count("<DataSet") == len(vtus)
    from idem_yade.results.plots import plot_all

    pngs = plot_all(out)
    names = {p.name for p in pngs}
    assert {"force_displacement.png", "grain_count_mass_fraction.png"} <= names
    assert all(p.stat().st_size > 10_000 for p in pngs)


def test_three_particle_short_run_breaks_and_conserves(tmp_path):
    setup = ThreeParticleSetup(grain_voxels=24, strength=45e6, output_every=1000, vtk_every=100000)
    sim = run_standalone(setup, tmp_path / "run", progress=False, n_steps=80000)
    ts = analysis.load_timeseries(tmp_path / "run")
    np.testing.assert_allclose(ts["mass_total"] + ts["fines_mass"], ts["mass_total"][0], rtol=1e-12, atol=0)
    assert len(sim.events) >= 1
    counts = ts["grain_count"]
    assert counts[0] == 3 and counts[-1] > 3
    assert np.all(np.isfinite(ts["kinetic_energy"]))
    # the top wall carried load before the first breakage
    first = sim.events[0].step
    assert ts["top_force"][ts["step"] <= first].max() > 1.0
    # lineage: every fragment names its parent, which existed, and is one generation deeper
    grains = analysis.load_grains(tmp_path / "run")
    generation = dict(zip(grains["id"].tolist(), grains["generation"].tolist()))
    parent_of = dict(zip(grains["id"].tolist(), grains["parent_id"].tolist()))
    known = dict(generation)  # the recorded grains, and (below) the fragments of earlier events
    for ev in sim.events:
        # the parent existed: recorded, or made by an earlier breakage (and broken before the next row)
        assert ev.parent not in ev.fragments and ev.parent in known
        for frag in ev.fragments:
            if frag in generation:  # its own rows name this parent, one generation deeper
                assert parent_of[frag] == ev.parent
                assert generation[frag] == known[ev.parent] + 1
            known[frag] = known[ev.parent] + 1
    assert any(f in generation for ev in sim.events for f in ev.fragments)
    summary = analysis.breakage_summary(tmp_path / "run")
    assert summary.originals == (0, 1, 2)
    assert summary.grain_count[0] == 3 and summary.grain_count[1] == counts[-1]
    assert set(summary.originals_broken) <= {0, 1, 2} and summary.originals_broken
    assert summary.first_peak > 1.0
    # the load the first breakage relieved: the top-wall force right after it is lower
    assert summary.events[0].force_after < summary.events[0].force_before


def test_breakage_off_keeps_the_grains(tmp_path):
    setup = ThreeParticleSetup(grain_voxels=20, breakage=False, output_every=500, vtk_every=100000)
    sim = run_standalone(setup, tmp_path / "run", progress=False, n_steps=3000)
    assert sim.events == []
    assert analysis.load_timeseries(tmp_path / "run")["grain_count"][-1] == 3


def test_existing_output_is_refused(tmp_path):
    out = tmp_path / "run"
    setup = SingleSphereSetup(grain_voxels=16, output_every=100, vtk_every=1000)
    run_standalone(setup, out, progress=False, n_steps=200)
    with pytest.raises(FileExistsError, match=str(out)):
        run_standalone(setup, out, progress=False, n_steps=200)
    run_standalone(setup, out, progress=False, n_steps=200, overwrite=True)


@pytest.mark.parametrize(
    "params, msg",
    [
        ({"strength": "-1"}, "strength"),
        ({"dt": "nan"}, "dt"),
        ({"damping": "1.5"}, "damping"),
        ({"no_such_thing": "1"}, "unknown parameter 'no_such_thing'"),
        ({"orientation": "sideways"}, "orientation"),
    ],
)
def test_bad_parameters_are_named(params, msg):
    with pytest.raises(ValueError, match=msg):
        setup_from_dict("three-particle", params)


def test_time_step_above_critical_is_refused():
    setup = SingleSphereSetup(grain_voxels=16, dt=1e-6, dt_mode="fixed")
    with pytest.raises(ValueError, match="above the stable time step"):
        StandaloneHost(setup.build())


def test_grains_that_do_not_fit_the_box_are_refused():
    setup = ThreeParticleSetup(grain_voxels=16, box=(0.5e-3, 0.5e-3, 2.5e-3))
    with pytest.raises(ValueError, match="does not fit"):
        setup.build()


def test_simulation_checks_every_interval_and_records_events(tmp_path):
    """Algorithm 1's loop: breakage is checked on the interval, events go to the recorder."""
    setup = SingleSphereSetup(grain_voxels=20, strength=10e6)
    host = StandaloneHost(setup.build())
    sim = Simulation(host, 20000, config=breakage_config(setup), check_every=500, output_every=1000)
    events = sim.run()
    # the checks fall on multiples of 500 steps of the nominal 1 ns in time, whatever the adaptive step
    assert events and all(abs(ev.time / 5e-7 - round(ev.time / 5e-7)) < 1e-6 for ev in events)
    assert host.step == 20000


def test_cli_run_standalone_short(tmp_path):
    """The CLI runs what it is asked: the parameters reach the run, and another seed gives another run."""
    from idem_yade.cli import main

    runs = {}
    for seed in (0, 0, 5):
        out = tmp_path / f"cli_{len(runs)}"
        code = main(["run", "three-particle", "--out", str(out), "--steps", "600", "--param", "grain_voxels", "16",
                     "--param", "output_every", "200", "--param", "vtk_every", "600",
                     "--param", "orientation_seed", str(seed)])
        assert code == 0
        assert (out / "plots" / "force_displacement.png").stat().st_size > 10_000
        runs[len(runs)] = analysis.load_run(out)
    a, b, c = runs[0], runs[1], runs[2]
    assert a.params["grain_voxels"] == 16 and a.params["orientation_seed"] == 0 and c.params["orientation_seed"] == 5
    assert a.series["step"].tolist() == [0, 200, 400, 600]
    # the same seed: the same run, bit for bit; another orientation seed: other initial orientations and motion
    assert np.array_equal(a.grains["quat"], b.grains["quat"]) and np.array_equal(a.series["top_force"],
                                                                                 b.series["top_force"])
    first = a.grains["step"] == 0
    assert not np.allclose(a.grains["quat"][first], c.grains["quat"][c.grains["step"] == 0])
    assert not np.array_equal(a.grains["pos"], c.grains["pos"])


def test_orientation_study_runs_and_plots(tmp_path):
    from idem_yade.ensemble import orientation_study

    png = orientation_study("three-particle", tmp_path / "study", seeds=[0, 1],
                            params={"grain_voxels": 16, "output_every": 500, "vtk_every": 100000},
                            n_steps=1000, workers=0)
    assert Path(png).exists() and Path(png).stat().st_size > 10_000
    runs = [analysis.load_run(tmp_path / "study" / f"orientation_{seed}") for seed in (0, 1)]
    # each member ran its own orientation: the seeds reached the runs and changed them
    assert [r.params["orientation_seed"] for r in runs] == [0, 1]
    q0, q1 = (r.grains["quat"][r.grains["step"] == 0] for r in runs)
    assert q0.shape == q1.shape == (3, 4) and not np.allclose(q0, q1)
    assert not np.array_equal(runs[0].grains["pos"], runs[1].grains["pos"])


@pytest.mark.yade
@pytest.mark.skipif(shutil.which("yade") is None, reason="yade is not installed (apt-get install yade)")
@pytest.mark.parametrize(
    "script, args",
    [
        ("single_sphere.py", ["grain_voxels=20", "max_steps=20000"]),
        ("three_particle.py", ["grain_voxels=24", "strength=45e6", "max_steps=80000"]),
    ],
)
def test_yade_runs_break_with_outputs(tmp_path, script, args):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    proc = subprocess.run(
        ["yade", "-n", "-x", str(ROOT / "yade_scripts" / script), *args,
         "output_every=500", "vtk_every=10000", f"out={tmp_path / 'y'}"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    ts = analysis.load_timeseries(tmp_path / "y")
    np.testing.assert_allclose(ts["mass_total"] + ts["fines_mass"], ts["mass_total"][0], rtol=1e-12, atol=0)
    assert ts["grain_count"][-1] >= 2
    # the time step in force (issue 11): O.dt, at most the scripts' dt of 1 ns
    assert np.all((ts["dt"] > 0.0) & (ts["dt"] <= 1e-9)) and np.all(ts["dt_min"][1:] <= ts["dt"][1:])
    with h5py.File(tmp_path / "y" / "timeseries.h5", "r") as f:
        assert f["events"]["parent"].shape[0] >= 1
    assert meshio.read(sorted(glob.glob(str(tmp_path / "y" / "vtk" / "grains_*.vtu")))[-1]).points.size > 0
    assert (tmp_path / "y" / "plots" / "force_displacement.png").exists()


def test_random_initial_strengths_are_seeded_weibull_draws():
    plain = ThreeParticleSetup(grain_voxels=16).build()
    # size-hardened about d_0 = 0.75 mm (docs/design.md §5)
    assert [b.meta["strength"] for b in plain.bodies.values()] == pytest.approx(
        [100e6 * (b.particle.equivalent_diameter / 0.75e-3) ** -1.0 for b in plain.bodies.values()], rel=1e-13)
    a = ThreeParticleSetup(grain_voxels=16, random_strength=True, strength_seed=5).build()
    b = ThreeParticleSetup(grain_voxels=16, random_strength=True, strength_seed=5).build()
    sa = [x.meta["strength"] for x in a.bodies.values()]
    assert sa == [x.meta["strength"] for x in b.bodies.values()]
    assert len(set(sa)) == 3 and all(s > 0 for s in sa)


def test_orientation_study_on_a_local_dask_cluster(tmp_path):
    """The ensemble path of DESIGN §8: members run in Dask worker processes."""
    from idem_yade.ensemble import orientation_study

    png = orientation_study("three-particle", tmp_path / "study", seeds=[3, 4],
                            params={"grain_voxels": 16, "output_every": 100, "vtk_every": 100000},
                            n_steps=300, workers=1)
    assert Path(png).stat().st_size > 10_000
    quats = []
    for seed in (3, 4):
        run = analysis.load_run(tmp_path / "study" / f"orientation_{seed}")
        assert run.series["step"][-1] == 300 and run.params["orientation_seed"] == seed
        quats.append(run.grains["quat"][run.grains["step"] == 0])
    assert not np.allclose(quats[0], quats[1])  # the workers ran different members


@pytest.mark.yade
@pytest.mark.skipif(shutil.which("yade") is None, reason="yade is not installed (apt-get install yade)")
@pytest.mark.parametrize("motion", [[], ["--motion", "engine", "--mirror-every", "10"]])
def test_cli_run_with_the_yade_engine(tmp_path, motion):
    out = tmp_path / "cli_yade"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    proc = subprocess.run(
        ["/usr/bin/python3", "-m", "idem_yade", "run", "single-sphere", "--engine", "yade", "--out", str(out),
         "--steps", "1000", "--param", "grain_voxels", "16", "--param", "vtk_every", "500", *motion],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    ts = analysis.load_timeseries(out)
    assert ts["step"][-1] == 1000
    assert analysis.load_params(out)["engine"] == "yade"
    if motion:  # the options reach the script
        assert "--motion=engine --mirror_every=10" in proc.stdout


def test_cli_motion_options_need_the_yade_engine(tmp_path, capsys):
    from idem_yade.cli import main

    assert main(["run", "single-sphere", "--motion", "engine", "--out", str(tmp_path / "x"), "--steps", "10"]) == 2
    assert "--motion and --mirror-every are for --engine yade" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_the_voxel_floor_is_reported_when_it_binds(caplog):
    """A 10-voxel sphere: 0.5 % of it is 3 voxels, below the 400-voxel floor asked for; the
    floor sets the minimum, the grain is comminuted, and the run says so (once)."""
    setup = SingleSphereSetup(grain_voxels=10, strength=1e6, min_fragment_voxels=400)
    assert breakage_config(setup).min_fragment_voxels == 400
    host = StandaloneHost(setup.build())
    sim = Simulation(host, 30000, config=breakage_config(setup), check_every=200, output_every=1000)
    with caplog.at_level("WARNING", logger="idem_yade.runner.loop"):
        sim.run()
    (ev,) = sim.events
    assert ev.mechanism == "comminution" and ev.min_fragment_limit == "voxels" and sim.unresolved == {0}
    assert ev.min_fragment_volume == pytest.approx(400 * (setup.diameter / 10) ** 3, rel=1e-12)
    assert sum("set by the voxel floor" in r.message for r in caplog.records) == 1


def test_two_grains_replaced_in_one_check_keep_the_engine_consistent():
    """Two breakages at one check (the three-particle runs do this): the contact model hands
    both parents' spring histories to their fragments without tripping over the other."""
    import sys as _sys

    _sys.path.insert(0, str(ROOT / "tests" / "yade_cases"))
    from _scenes import kicked_three_particle
    from idem_yade.mechanics.integrator import Engine

    _, scene = kicked_three_particle()
    engine = Engine(scene)
    for _ in range(30):  # until both grains touch something (the kicks bring them together)
        engine.step(50, want_details=True)
        touching = engine.last_contacts.pairs()
        first, second = sorted(scene.bodies)[:2]
        if {first, second} <= set(touching[:, 0].tolist()) | set(touching[:, 1].tolist()):
            break
    else:
        raise AssertionError("the kicked grains never touched")
    engine.sync()
    for gid in (first, second):  # a "fragment" that is the whole grain, moving as it did
        b = scene.bodies[gid]
        scene.replace_body(gid, [dict(particle=b.particle, pos=b.pos, quat=b.quat, vel=b.vel, angvel=b.angvel,
                                      meta={"parent": gid, "generation": 1})])
    engine.step(10, want_details=True)
    assert len(engine.ids) == 3 and np.all(np.isfinite(engine.pos))


def test_a_concave_spot_s_point_is_moved_onto_the_grain():
    """Two fragments touching along a curved fracture face: the force-weighted mean of the
    spot's nodes lies outside the grain; the load goes to the spot's node nearest to it."""
    from types import SimpleNamespace

    from idem_yade.particles import grains
    from idem_yade.particles.particle import ImageParticle
    from idem_yade.runner.loop import _spot_points_on_grain

    h = 1e-5
    p = ImageParticle.from_mask(grains.sphere(20), h, density=2650.0)
    r = 10 * h
    view = SimpleNamespace(id=5, particle=p, pos=np.array([1e-3, 0.0, 0.0]), quat=np.array([1.0, 0.0, 0.0, 0.0]))
    # a ring of contact nodes around the x axis (a cap of the sphere, seen from outside: concave for the other)
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = view.pos + np.stack([np.full(12, 0.6 * r), 0.8 * r * np.cos(ang), 0.8 * r * np.sin(ang)], axis=1)
    nodes = SimpleNamespace(point=ring, other=np.full(12, 9))
    far = view.pos + np.array([1.4 * r, 0.0, 0.0])  # 4 voxels outside
    on = view.pos + np.array([0.0, 0.0, 0.99 * r])
    patches = SimpleNamespace(point=np.array([far, on]), other=np.array([9, 3]))
    got = _spot_points_on_grain(view, patches, nodes)
    assert any(np.allclose(got[0], q) for q in ring)  # the nearest node of that spot
    np.testing.assert_array_equal(got[1], on)  # a point on the grain stays
    np.testing.assert_array_equal(patches.point[0], far)  # the patches are not changed
