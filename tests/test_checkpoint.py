"""Checkpoints and resume (issue 14): the whole state in documented HDF5, and resumed runs equal to uninterrupted ones.

The interrupt-and-resume tests kill a run with breakage in it by SIGKILL right after a
checkpoint (tests/run_and_kill.py), resume it the way a user does (``idem-yade resume``,
``yade ... resume=1``), and compare every dataset of its ``timeseries.h5`` with an
uninterrupted run's (tools/compare_runs.py): bit for bit in the standalone engine, the
time column to round-off in YADE (``O.time`` cannot be set; everything else is exact).
"""

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from idem_yade import cli
from idem_yade.experiments.setups import SingleSphereSetup
from idem_yade.hosts.standalone import StandaloneHost
from idem_yade.mechanics.contact import ContactModel, ContactParams
from idem_yade.particles import grains
from idem_yade.particles.particle import ImageParticle
from idem_yade.results import analysis
from idem_yade.results import checkpoint as ck
from idem_yade.runner import Simulation, breakage_config, run_standalone

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import compare_runs  # noqa: E402

YADE = shutil.which("yade")

#: A single sphere that splits at step 10,000 (checked below), with outputs every 500 steps.
# (the sphere starts touching both plates: at 0.042 m/s it first breaks after 10,690 steps, once)
RUN = dict(experiment="single_sphere", grain_voxels="20", strength="10e6", min_fragment_voxels="16",
           output_every="500", vtk_every="2000", top_velocity="0.042")
N_STEPS = 16000


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    return env


def _cli(*args):
    """``python3 -m idem_yade ARGS`` with the environment of the killed runs (results depend on the BLAS threads)."""
    return subprocess.run([sys.executable, "-m", "idem_yade", *map(str, args)], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=600)


def _run_and_kill(engine, kill_at, out, late=False, **extra):
    args = dict(RUN, max_steps=N_STEPS, checkpoint_every=1000, **extra)
    if late:
        args["late"] = "1"
    cmd = ([YADE, "-n", "-x"] if engine == "yade" else [sys.executable])
    cmd += [str(ROOT / "tests" / "run_and_kill.py"), engine, str(kill_at), str(out)] + [f"{k}={v}" for k, v in args.items()]
    return subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)


# ---------------------------------------------------------------------------------------
# the format
# ---------------------------------------------------------------------------------------


def test_generic_values_round_trip_with_their_types(tmp_path):
    from idem_yade.breakage.breaker import BreakageConfig

    state = {
        "ints": [1, 2, 3], "floats": (0.1, 1 / 3), "mixed": [1, 2.5, "a", None, True],
        "big": 2**100, "neg": -7, "flag": False, "text": "ü", "none": None,
        "array": np.arange(12.0).reshape(4, 3), "empty": np.zeros((0, 3)), "bools": np.array([True, False]),
        "map": {(0, 1, 2): (np.ones(3), np.arange(3)), (1, 4, 5): (np.zeros(3), np.arange(3))},
        "ids": {3: np.array([1.0, 0.0, 0.0, 0.0]), 7: np.array([0.0, 1.0, 0.0, 0.0])},
        "set": {5, 3, 9}, "tuples": [(1, 2), (3, 4)], "nested": {"a": {"b": [np.eye(2), np.ones(3)]}},
        "config": BreakageConfig(strength=3e6), "rng": np.random.default_rng(4).bit_generator.state,
    }
    path = ck.write_checkpoint(tmp_path / "c.h5", state)
    back = ck.read_checkpoint(path)
    assert set(back) == set(state)
    for key in ("ints", "floats", "mixed", "big", "neg", "flag", "text", "none", "set", "tuples", "config", "rng"):
        assert back[key] == state[key] and type(back[key]) is type(state[key]), key
    assert [type(v) for v in back["mixed"]] == [int, float, str, type(None), bool]
    np.testing.assert_array_equal(back["array"], state["array"])
    assert back["empty"].shape == (0, 3) and back["bools"].dtype == bool
    assert set(back["map"]) == set(state["map"])
    for k, (a, b) in state["map"].items():
        np.testing.assert_array_equal(back["map"][k][0], a)
        np.testing.assert_array_equal(back["map"][k][1], b)
    assert sorted(back["ids"]) == [3, 7]
    np.testing.assert_array_equal(back["nested"]["a"]["b"][0], np.eye(2))
    # h5py reads it without us: the documented root attributes
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == ck.FORMAT and f.attrs["format_version"] == ck.FORMAT_VERSION
        assert f["array"].attrs["kind"] == "ndarray"


def test_an_unknown_object_is_refused_with_its_place(tmp_path):
    with pytest.raises(TypeError, match="/part/thing"):
        ck.write_checkpoint(tmp_path / "c.h5", {"part": {"thing": object()}})
    assert not (tmp_path / "c.h5").exists()  # nothing half-written under the target name


def test_particles_round_trip_bit_for_bit_and_a_wrong_field_is_refused(tmp_path):
    p = ImageParticle.from_mask(grains.angular_grain(14, seed=2), 5e-5, density=2650.0)
    ck.write_checkpoint(tmp_path / "c.h5", {"p": p})
    q = ck.read_checkpoint(tmp_path / "c.h5")["p"]
    for name in ImageParticle.__slots__:
        a, b = getattr(p, name), getattr(q, name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), name
        else:
            assert a == b, name
    state = ck.particle_state(p)
    state["smoothing"] = state["smoothing"] * 0.5  # the field no longer rebuilds to the same bits
    with pytest.raises(ValueError, match="does not rebuild bit for bit"):
        ck.particle_from_state(state)
    # with fields=True the stored field is used as it is
    ck.write_checkpoint(tmp_path / "f.h5", {"p": p}, fields=True)
    with h5py.File(tmp_path / "f.h5", "r") as f:
        assert "field" in f["p"] and "field" not in h5py.File(tmp_path / "c.h5", "r")["p"]
    np.testing.assert_array_equal(ck.read_checkpoint(tmp_path / "f.h5")["p"].field, p.field)


def test_damaged_and_foreign_files_are_refused_naming_them(tmp_path):
    bad = tmp_path / "checkpoint.h5"
    bad.write_bytes(b"\x89HDF not really" * 50)
    with pytest.raises(ValueError, match=str(bad)):
        ck.read_checkpoint(bad)
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["format"] = "something else"
    with pytest.raises(ValueError, match="not an idem_yade checkpoint"):
        ck.read_checkpoint(tmp_path / "other.h5")
    with pytest.raises(FileNotFoundError, match="no checkpoint.h5"):
        ck.find_checkpoint(tmp_path / "nowhere")


def test_checkpointer_arguments_are_checked():
    for kw, name in (({"every_steps": 0}, "checkpoint_every"), ({"every_steps": 1.5}, "checkpoint_every"),
                     ({"every_seconds": float("nan")}, "checkpoint_seconds"), ({"every_seconds": -1}, "checkpoint_seconds")):
        with pytest.raises(ValueError, match=name):
            ck.Checkpointer("c.h5", **kw)


# ---------------------------------------------------------------------------------------
# the contact model's state
# ---------------------------------------------------------------------------------------


def _model_pair():
    h = 0.75e-3 / 14
    a = ImageParticle.from_mask(grains.angular_grain(14, seed=1), h, density=2650.0)
    b = ImageParticle.from_mask(grains.angular_grain(14, seed=5), h, density=2650.0)
    m = ContactModel(ContactParams())
    m.add_body(3, a)
    m.add_body(8, b)
    m.add_wall(9, (0.0, 0.0, 1.0))
    r = a.bounding_radius + b.bounding_radius
    pos = np.array([[0.0, 0.0, a.bounding_radius], [0.2 * r, 0.0, 0.85 * r + a.bounding_radius]])
    return m, (a, b), pos


def test_contact_model_state_continues_bit_for_bit():
    """Histories, pair list, culling bounds: a model restored mid-contact gives the same forces as the original."""
    m, (a, b), pos = _model_pair()
    quat = np.array([[1.0, 0, 0, 0], [0.9, 0.1, 0.3, 0.2]])
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    vel = np.array([[1e-3, 0, 0], [-2e-2, 1e-2, -5e-2]])
    angvel = np.array([[0, 0, 30.0], [10.0, -5.0, 0]])
    wall_pos, wall_vel = np.zeros((1, 3)), np.zeros((1, 3))
    dt = 1e-8

    def step(model, pos):
        res = model.compute(model.ids, pos, quat, vel, angvel, wall_pos, wall_vel, dt)
        return pos + vel * dt, res

    for _ in range(40):
        pos, res = step(m, pos)
    assert res.n_contact_nodes > 0 and np.any(m._histbuf != 0.0)  # frictional contacts are on
    state = m.get_state()
    twin = ContactModel(ContactParams())
    twin.add_body(3, a)
    twin.add_body(8, b)
    twin.add_wall(9, (0.0, 0.0, 1.0))
    twin.set_state(state)
    p1 = p2 = pos
    for _ in range(60):
        p1, r1 = step(m, p1)
        p2, r2 = step(twin, p2)
        assert np.array_equal(r1.force, r2.force) and np.array_equal(r1.torque, r2.torque)
        assert np.array_equal(r1.wall_force, r2.wall_force)
    assert m.n_rebuilds == twin.n_rebuilds
    # a model holding other bodies refuses the state
    other = ContactModel(ContactParams())
    other.add_body(3, a)
    with pytest.raises(ValueError, match=r"bodies \[3, 8\]"):
        other.set_state(state)


# ---------------------------------------------------------------------------------------
# standalone: interrupt and resume
# ---------------------------------------------------------------------------------------


def _one_breakage_between_the_kills(events):
    """One breakage, after the late kill's rows (9,500) and before the early kill (12,000): the kills straddle it."""
    steps = events["step"].tolist()
    return len(steps) == 1 and 9500 < steps[0] < 12000


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("ck") / "whole"
    proc = _run_and_kill("standalone", -1, out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    events = analysis.load_events(out)
    assert _one_breakage_between_the_kills(events)
    return out


@pytest.mark.parametrize("kill_at, late", [(12000, False), (9000, True)], ids=["after-breakage", "before-late"])
def test_standalone_run_killed_after_a_checkpoint_resumes_bit_for_bit(uninterrupted, tmp_path, kill_at, late):
    out = tmp_path / "killed"
    proc = _run_and_kill("standalone", kill_at, out, late=late)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    with h5py.File(out / "checkpoint.h5", "r") as f:
        assert f.attrs["step"] == kill_at and f.attrs["engine"] == "standalone"
    rows = analysis.load_timeseries(out)["step"]
    assert rows[-1] >= kill_at + (500 if late else 0)  # a late kill leaves rows past the checkpoint
    proc = _cli("resume", out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    diffs, n = compare_runs.compare(uninterrupted, out)
    assert n > 60 and diffs == []
    assert cli.main(["resume", str(out)]) == 1  # complete: nothing to resume


def test_interrupted_overwrite_keeps_the_old_run_and_resume_replaces_it(tmp_path):
    """In this process (its own BLAS threads): Ctrl-C during an overwrite, then resume, equals one whole run."""
    out = tmp_path / "run"
    setup = SingleSphereSetup(grain_voxels=20, strength=10e6, min_fragment_voxels=16, output_every=500, vtk_every=2000)
    run_standalone(setup, out, n_steps=1000, progress=False)
    (out / "notes.txt").write_text("mine")
    old = analysis.load_timeseries(out)["step"].tolist()

    def interrupt(step, path):
        if step >= 12000:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C: checkpoint at the next stop, then RunInterrupted

    with pytest.raises(ck.RunInterrupted) as info:
        run_standalone(setup, out, n_steps=N_STEPS, progress=False, overwrite=True, checkpoint_every=1000,
                       on_checkpoint=interrupt)
    assert info.value.exit_code == 130 and info.value.step == 12000
    partial = out.parent / ".run.partial"
    assert analysis.load_timeseries(out)["step"].tolist() == old  # the previous run, untouched
    assert (partial / "checkpoint.h5").is_file()
    assert cli.main(["resume", str(out)]) == 0
    assert not partial.exists() and (out / "notes.txt").read_text() == "mine"
    whole = tmp_path / "whole"
    run_standalone(setup, whole, n_steps=N_STEPS, progress=False)
    diffs, _ = compare_runs.compare(whole, out)
    assert diffs == []


def test_standalone_host_state_round_trip_keeps_every_body_and_wall():
    setup = SingleSphereSetup(grain_voxels=16, strength=2e6, min_fragment_voxels=16)
    host = StandaloneHost(setup.build())
    sim = Simulation(host, 14000, config=breakage_config(setup), check_every=200, output_every=1000)
    sim.run()
    assert len(sim.events) >= 1
    state = host.get_state()
    twin = StandaloneHost.from_state(state)
    assert list(twin.scene.bodies) == list(host.scene.bodies) and twin.step == host.step
    assert twin.scene._next_id == host.scene._next_id and twin.scene._retired == host.scene._retired
    for name in ("pos", "quat", "vel", "angvel", "angmom", "wall_pos", "wall_force"):
        assert np.array_equal(getattr(twin.engine, name), getattr(host.engine, name)), name
    host.advance(3000, want_details=False)
    twin.advance(3000, want_details=False)
    assert np.array_equal(twin.engine.pos, host.engine.pos) and np.array_equal(twin.engine.angmom, host.engine.angmom)


# ---------------------------------------------------------------------------------------
# YADE: interrupt and resume
# ---------------------------------------------------------------------------------------


@pytest.mark.yade
@pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')")
@pytest.mark.parametrize("motion", ["newton", "engine"])
def test_yade_run_killed_after_a_checkpoint_resumes_to_round_off(tmp_path, motion):
    """Either way of moving the grains in YADE (``motion=``): the resumed run is the uninterrupted one to round-off."""
    extra = dict(shape="none", progress_seconds="0", motion=motion)
    whole = tmp_path / "whole"
    proc = _run_and_kill("yade", -1, whole, **extra)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert _one_breakage_between_the_kills(analysis.load_events(whole))
    out = tmp_path / "killed"
    proc = _run_and_kill("yade", 9000, out, late=True, **extra)
    assert proc.returncode == -signal.SIGKILL, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert analysis.load_timeseries(out)["step"][-1] >= 9500
    proc = _cli("resume", out)  # runs yade_scripts/single_sphere.py out=... resume=1 shape=none
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "resume=1" in proc.stdout and "--shape=none" in proc.stdout and "at step 9,000" in proc.stdout
    diffs, n = compare_runs.compare(whole, out)
    # O.time cannot be set in YADE: the resumed time is the checkpoint's plus O.time, equal to round-off
    assert n > 60 and {name for name, _ in diffs} <= {"series/time", "events/time"}, diffs
    assert compare_runs.compare(whole, out, rtol=1e-12)[0] == []
    assert analysis.load_events(out)["step"].tolist() == analysis.load_events(whole)["step"].tolist()


def test_a_checkpoint_written_before_the_modules_moved_still_reads(tmp_path):
    # issue 25 moved idem_yade.simulation to idem_yade.runner.loop: a checkpoint that names
    # a class by its old module reads as the same class
    from idem_yade.runner.loop import Fines

    path = tmp_path / "old.h5"
    ck.write_checkpoint(path, {"fines": Fines()})
    with h5py.File(path, "r+") as f:
        (name,) = [n for n in _groups_with_class(f) if f[n].attrs["class"].endswith(":Fines")]
        f[name].attrs["class"] = "idem_yade.simulation:Fines"
    assert isinstance(ck.read_checkpoint(path)["fines"], Fines)


def _groups_with_class(f):
    found = []
    f.visititems(lambda n, o: found.append(n) if "class" in o.attrs else None)
    return found
