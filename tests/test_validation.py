"""Every bad input refused before anything is touched, with the parameter or file and its value (issue 14).

One section per defect of the issue; each test failed before its fix. The YADE side is
run under ``yade -n -x`` (tests/yade_cases/case_validation.py and the scripts).
"""

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from idem_yade import cli
from idem_yade.breakage.breaker import LOAD_TOLERANCE, break_particle
from idem_yade.experiments import setups
from idem_yade.experiments.setups import SingleSphereSetup, ThreeParticleSetup, available_memory, setup_from_dict
from idem_yade.hosts.standalone import StandaloneHost
from idem_yade.particles import grains
from idem_yade.particles.frames import quat_to_matrix
from idem_yade.particles.particle import ImageParticle
from idem_yade.results import analysis
from idem_yade.runner import run_standalone

ROOT = Path(__file__).resolve().parents[1]
YADE = shutil.which("yade")

SMALL = ["--param", "grain_voxels", "12", "--param", "output_every", "200", "--param", "vtk_every", "400"]


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    return env


def _main(argv):
    """``cli.main`` as the shell sees it: argparse's usage errors are exit code 2 too."""
    try:
        return cli.main(argv)
    except SystemExit as exc:
        return exc.code


def _snapshot(folder):
    """Every file of a folder with its bytes: what "left as it was" means."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(Path(folder).rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished short single-sphere run (timeseries, checkpoint, VTK, plots) and a note of the user's."""
    out = tmp_path_factory.mktemp("prev") / "run"
    assert cli.main(["run", "single-sphere", "--out", str(out), "--steps", "600", *SMALL]) == 0
    (out / "notes.txt").write_text("the user's own file")
    return out


# ---------------------------------------------------------------------------------------
# 1. a failed --overwrite leaves the previous run as it was
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("args, code", [
    (["--param", "min_fragment_voxels", " -3"], 1),
    (["--steps", "-5"], 2),
    (["--param", "dt", "1e-6", "--param", "dt_mode", "fixed"], 1),  # a fixed dt above the stable one
    (["--param", "grain_voxels", "64"], 1),  # the memory estimate, under a 1 MB limit (below)
])
def test_a_refused_overwrite_leaves_the_previous_run(finished_run, tmp_path, args, code, capsys, monkeypatch):
    monkeypatch.setattr(setups, "available_memory", lambda **kw: (1e6, "a test limit"))
    out = tmp_path / "run"
    shutil.copytree(finished_run, out)
    before = _snapshot(out)
    assert len(before) >= 12
    argv = ["run", "single-sphere", "--out", str(out), "--overwrite", "--steps", "600", *SMALL, *args]
    assert _main(argv) == code
    assert _snapshot(out) == before
    assert not (tmp_path / ".run.partial").exists()
    capsys.readouterr()


def test_a_run_failing_midway_leaves_the_previous_run_and_keep_partial_replaces_it(finished_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished_run, out)
    before = _snapshot(out)
    setup = SingleSphereSetup(grain_voxels=12, output_every=200, vtk_every=400)

    def crash(info):
        if info["step"] >= 400:
            raise RuntimeError("the machine fell over")

    with pytest.raises(RuntimeError, match="fell over"):
        run_standalone(setup, out, n_steps=1000, overwrite=True, progress=crash, progress_seconds=0.0)
    assert _snapshot(out) == before and not (tmp_path / ".run.partial").exists()
    # keep_partial: the partial run replaces the old one; the user's own file stays
    with pytest.raises(RuntimeError, match="fell over"):
        run_standalone(setup, out, n_steps=1000, overwrite=True, keep_partial=True, progress=crash,
                       progress_seconds=0.0)
    assert analysis.load_timeseries(out)["step"].tolist() == [0, 200, 400]
    assert (out / "notes.txt").read_text() == "the user's own file"
    assert not (out / "plots").exists() or not any((out / "plots").glob("*.png"))  # the old run's plots went


def test_a_complete_overwrite_replaces_only_the_runs_own_files(finished_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished_run, out)
    old_frames = sorted((out / "vtk").glob("grains_*.vtu"))
    assert cli.main(["run", "single-sphere", "--out", str(out), "--overwrite", "--steps", "200", *SMALL]) == 0
    assert analysis.load_timeseries(out)["step"].tolist() == [0, 200]
    assert len(sorted((out / "vtk").glob("grains_*.vtu"))) == 2 < len(old_frames)  # no stale frame left
    assert (out / "notes.txt").read_text() == "the user's own file"
    assert not (tmp_path / ".run.partial").exists()


@pytest.mark.yade
@pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')")
def test_yade_refuses_before_touching_the_previous_run_and_names_everything(finished_run, tmp_path):
    """The YADE side: bad options, dt, memory, overlaps (the standalone engine's message), the outputs untouched."""
    prev = tmp_path / "run"
    shutil.copytree(finished_run, prev)
    before = _snapshot(prev)
    out = tmp_path / "validation.json"
    proc = subprocess.run([YADE, "-n", "-x", str(ROOT / "tests" / "yade_cases" / "case_validation.py"), str(out),
                           str(prev)], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(out.read_text())
    p = r["params"]
    assert "max_steps" in p["max_steps_negative"] and "-5" in p["max_steps_negative"]
    assert "max_steps" in p["steps_nan"] and "nan" in p["steps_nan"]
    assert "summary_every" in p["summary_every_zero"] and "0" in p["summary_every_zero"]
    assert "n_grains" in p["n_grains_fraction"] and "1.5" in p["n_grains_fraction"]
    assert "grain_voxels" in p["grain_voxels_inf"] and "grain_voxels" in p["grain_voxels_none"]
    assert "strength" in p["strength_negative_e"] and "-1000000.0" in p["strength_negative_e"]
    assert "progress_seconds" in p["progress_seconds_nan"] and "checkpoint_every" in p["checkpoint_every_zero"]
    assert "resume" in p["resume_without_out"] and p["fine"] is None
    run = r["run"]
    assert "above the stable time step" in run["dt_above_critical"] and "allow_large_dt" in run["dt_above_critical"]
    assert "min_fragment_voxels" in run["min_fragment_voxels"] and "-3" in run["min_fragment_voxels"]
    assert "GB" in run["memory"] and "grain_voxels = 64" in run["memory"] and "a test limit" in run["memory"]
    assert "max_steps" in run["max_steps"]
    assert _snapshot(prev) == before and not (tmp_path / ".run.partial").exists()
    for label in ("wall", "grain"):
        standalone, yade = r["overlap"][label]
        assert standalone is not None and standalone == yade  # the same message: the pair and the depth
        assert re.search(r"body \d+ and (wall|body) \d+: [0-9.e-]+ m deep", yade)


@pytest.mark.yade
@pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')")
def test_yade_run_failing_midway_leaves_the_previous_run(finished_run, tmp_path):
    prev = tmp_path / "run"
    shutil.copytree(finished_run, prev)
    before = _snapshot(prev)
    proc = subprocess.run([YADE, "-n", "-x", str(ROOT / "tests" / "run_and_kill.py"), "yade", "400", str(prev),
                           "fail=1", "experiment=single_sphere", "grain_voxels=12", "output_every=200",
                           "vtk_every=400", "max_steps=1000", "checkpoint_every=200", "overwrite=1", "shape=none"],
                          cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode != 0 and "a failure mid-run" in proc.stdout + proc.stderr
    assert _snapshot(prev) == before and not (tmp_path / ".run.partial").exists()


# ---------------------------------------------------------------------------------------
# 2. the memory estimate
# ---------------------------------------------------------------------------------------


def test_grain_voxels_beyond_the_machines_memory_is_refused_with_the_estimate_and_the_limit(monkeypatch):
    setup = ThreeParticleSetup(grain_voxels=1000)
    have, source = available_memory()
    assert have is not None and have > 0

    def no_raster(*args, **kwargs):  # the check must come first: never rasterise a 1000-voxel grain here
        raise AssertionError("the grains were built before the memory check")

    monkeypatch.setattr(setups.grains, "angular_grain", no_raster)
    monkeypatch.setattr(setups.grains, "sphere", no_raster)
    with pytest.raises(ValueError, match=r"grain_voxels = 1000 needs about [0-9.]+ GB .* more than the [0-9.]+ GB"):
        setup.build()  # refused before any grid is allocated (it would need > 100 GB)
    with pytest.raises(ValueError, match="grain_voxels = 1000"):
        SingleSphereSetup(grain_voxels=1000).build()
    assert setup.memory_estimate() > 1e11
    # and one that fits passes; under a smaller limit it is refused
    small = ThreeParticleSetup(grain_voxels=48)
    need = small.check_memory()
    assert 2e7 < need < 2e8  # measured peak 4.6e7 B for this build (setups.BYTES_PER_GRID_VOXEL)
    with pytest.raises(ValueError, match=r"more than the 0.01 GB this process may still use \(a test limit\)"):
        small.check_memory(available=(1e7, "a test limit"))
    with pytest.raises(ValueError, match="grain_voxels = 64"):
        SingleSphereSetup(grain_voxels=64).check_memory(available=(1e6, "a test limit"))


def test_available_memory_reads_meminfo_cgroups_v1_and_v2(tmp_path):
    proc = tmp_path / "proc"
    (proc / "self").mkdir(parents=True)
    (proc / "meminfo").write_text("MemTotal:  8000000 kB\nMemAvailable:  4000000 kB\n")
    (proc / "self" / "status").write_text("VmSize:  100 kB\n")
    none = tmp_path / "nocgroup"
    none.mkdir()
    assert available_memory(proc=str(proc), cgroup=str(none)) == (4000000 * 1024, "MemAvailable in /proc/meminfo")
    v2 = tmp_path / "v2"
    v2.mkdir()
    (v2 / "memory.max").write_text("2000000000\n")
    (v2 / "memory.current").write_text("500000000\n")
    have, source = available_memory(proc=str(proc), cgroup=str(v2))
    assert have == 1_500_000_000 and "cgroup v2" in source
    (v2 / "memory.max").write_text("max\n")  # no limit set
    assert available_memory(proc=str(proc), cgroup=str(v2))[0] == 4000000 * 1024
    v1 = tmp_path / "v1"
    (v1 / "memory").mkdir(parents=True)
    (v1 / "memory" / "memory.limit_in_bytes").write_text("1000000000\n")
    (v1 / "memory" / "memory.usage_in_bytes").write_text("200000000\n")
    have, source = available_memory(proc=str(proc), cgroup=str(v1))
    assert have == 800_000_000 and "cgroup v1" in source


# ---------------------------------------------------------------------------------------
# 3. break_particle checks its loads
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sphere_at_111():
    h = 0.75e-3 / 20
    p = ImageParticle.from_mask(grains.sphere(20), h, density=2650.0)
    rot = quat_to_matrix(np.array([0.8, 0.2, -0.4, 0.4]) / np.linalg.norm([0.8, 0.2, -0.4, 0.4]))
    pos = np.ones(3)
    r = p.bounding_radius
    body = np.array([[0.0, 0.0, r], [0.0, 0.0, -r]])
    force = np.array([[0.0, 0.0, -200.0], [0.0, 0.0, 200.0]]) @ rot.T
    return p, pos, rot, body, force


def _break(p, pos, rot, points, forces, **kw):
    return break_particle(p, pos=pos, rot=rot, vel=np.zeros(3), angvel=np.zeros(3), patch_points=points,
                          patch_forces=forces, strength=1e3, **kw)


def test_loads_on_the_surface_in_the_world_frame_break_the_grain(sphere_at_111):
    p, pos, rot, body, force = sphere_at_111
    res = _break(p, pos, rot, pos + body @ rot.T, force)
    assert res.broken and len(res.fragments) == 2


@pytest.mark.parametrize("offset", [10e-3, 1.0])
def test_loads_far_outside_the_grain_are_refused_with_the_distance(sphere_at_111, offset):
    p, pos, rot, body, force = sphere_at_111
    world = pos + body @ rot.T
    world[1] += offset * (rot @ np.array([0.0, 0.0, -1.0]))  # pushed away from the surface
    with pytest.raises(ValueError, match=r"patch_points\[1\] = .* m is ([0-9.e-]+) m outside the grain's surface") as e:
        _break(p, pos, rot, world, force)
    dist = float(re.search(r"is ([0-9.e-]+) m outside", str(e.value)).group(1))
    assert dist == pytest.approx(offset, rel=0.05)
    assert "tolerance" in str(e.value)


def test_body_frame_points_for_a_placed_grain_are_named_as_such(sphere_at_111):
    p, pos, rot, body, force = sphere_at_111
    with pytest.raises(ValueError, match="lie on the grain in its body frame: give world points"):
        _break(p, pos, rot, body, force)


def test_the_tolerance_is_stated_and_applies(sphere_at_111):
    p, pos, rot, body, force = sphere_at_111
    tol = max(LOAD_TOLERANCE * p.equivalent_diameter, 2 * p.voxel_size)
    outward = rot @ np.array([0.0, 0.0, 1.0])
    near = pos + body @ rot.T
    near[0] += 0.5 * tol * outward  # within the tolerance: accepted
    assert _break(p, pos, rot, near, force).broken
    near[0] += 1.0 * tol * outward  # 1.5 tolerances out: refused
    with pytest.raises(ValueError, match=r"patch_points\[0\]"):
        _break(p, pos, rot, near, force)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_forces_are_refused_naming_the_row(sphere_at_111, bad):
    p, pos, rot, body, force = sphere_at_111
    f = force.copy()
    f[1, 2] = bad
    with pytest.raises(ValueError, match=r"patch_forces\[1\]"):
        _break(p, pos, rot, pos + body @ rot.T, f)
    with pytest.raises(ValueError, match=r"node_forces\[0\]"):
        _break(p, pos, rot, pos + body @ rot.T, force, node_points=pos + body[:1] @ rot.T, node_forces=f[1:])


# ---------------------------------------------------------------------------------------
# 4–5. every value reaches the checks; every message names the parameter or file
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("argv", [
    ["--param", "strength", "-1e6"], ["--param", "strength=-1e6"], ["--param=strength=-1e6"],
    ["--param", "strength", "-5"], ["--param", "strength", "-inf"], ["--param", "strength", "-.5E+3"],
])
def test_negative_numbers_in_any_notation_reach_the_check(tmp_path, capsys, argv):
    out = tmp_path / "x"
    assert cli.main(["run", "three-particle", "--out", str(out), *argv]) == 1
    err = capsys.readouterr().err
    assert "strength must be finite and positive, got -" in err and "usage" not in err
    assert not out.exists()


@pytest.mark.parametrize("params, text", [
    ({"grain_voxels": "nan"}, "grain_voxels must be a whole number, got 'nan'"),
    ({"grain_voxels": "inf"}, "grain_voxels must be a whole number, got 'inf'"),
    ({"grain_voxels": "none"}, "grain_voxels cannot be none"),
    ({"n_grains": "1.5"}, "n_grains must be a whole number, got '1.5'"),
    ({"orientation_seed": "-1"}, "orientation_seed must be >= 0, got -1"),
    ({"diameter_spread": "5"}, r"diameter_spread must be in \[0, 1\)"),
    ({"strength": "none"}, "strength cannot be none"),
    ({"strength": "lots"}, "strength must be a number, got 'lots'"),
    ({"box": "1e-3 x 2e-3"}, "box must be numbers"),
    ({"breakage": "maybe"}, "breakage must be true/false"),
    ({"walls_mu": "-0.1"}, "walls_mu must be finite and >= 0"),
])
def test_text_values_are_refused_naming_the_parameter_and_value(params, text):
    with pytest.raises(ValueError, match=text):
        setup_from_dict("three-particle", params)


@pytest.mark.parametrize("kw, text", [
    ({"grain_voxels": float("nan")}, "grain_voxels must be a whole number >= 8, got nan"),
    ({"grain_voxels": None}, "grain_voxels must be a whole number >= 8, got None"),
    ({"n_grains": 1.5}, "n_grains must be a whole number >= 1, got 1.5"),
    ({"check_every": 0}, "check_every must be >= 1, got 0"),
    ({"strength": None}, "strength must be a number, got None"),
    ({"diameter_spread": 5}, r"diameter_spread must be in \[0, 1\)"),
])
def test_python_values_are_refused_naming_the_parameter_and_value(kw, text):
    with pytest.raises(ValueError, match=text):
        ThreeParticleSetup(**kw)
    assert ThreeParticleSetup(grain_voxels=24.0).grain_voxels == 24  # an integral float is a whole number


@pytest.mark.parametrize("kind, suffix", [(k, s) for k in ("truncated", "garbage") for s in (".npy", ".tif", ".h5")]
                         + [("pickled", ".npy")])
def test_damaged_mask_files_are_refused_naming_the_path(tmp_path, kind, suffix):
    good = grains.save_mask(tmp_path / f"good{suffix}", grains.sphere(10))
    path = tmp_path / f"{kind}{suffix}"
    if kind == "truncated":
        data = good.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "garbage":
        path.write_bytes(b"not an image at all " * 40)
    else:
        np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match=re.escape(str(path))):
        grains.load_mask(path)


def test_a_corrupt_timeseries_is_refused_naming_the_path(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "timeseries.h5").write_bytes(b"\x00" * 4000)
    with pytest.raises(ValueError, match=re.escape(str(out / "timeseries.h5"))):
        analysis.load_run(out)
    assert cli.main(["plot", str(out)]) == 1
    assert str(out / "timeseries.h5") in capsys.readouterr().err
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["format"] = "a stranger's file"
    with pytest.raises(ValueError, match="not an idem_yade time series"):
        analysis.load_timeseries(tmp_path / "other.h5")


def test_advice_has_its_command_line_form_and_the_flag_works(tmp_path, capsys):
    out = tmp_path / "x"
    argv = ["run", "single-sphere", "--out", str(out), "--steps", "20", *SMALL, "--param", "dt", "3e-8",
            "--param", "dt_mode", "fixed"]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert "allow_large_dt=True (on the command line: --allow-large-dt)" in err and not out.exists()
    assert cli.main(argv + ["--allow-large-dt"]) == 0
    assert analysis.load_timeseries(out)["step"][-1] == 20
    assert cli.main(argv) == 1
    assert "(on the command line: --overwrite)" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------
# 6. one meaning for step counts
# ---------------------------------------------------------------------------------------


def test_steps_zero_runs_no_step_and_negative_is_refused_standalone(tmp_path, capsys):
    out = tmp_path / "zero"
    assert cli.main(["run", "single-sphere", "--out", str(out), "--steps", "0", *SMALL]) == 0
    assert analysis.load_timeseries(out)["step"].tolist() == [0]
    for bad in ("-5", "-1e3", "nan", "1.5"):
        assert _main(["run", "single-sphere", "--out", str(tmp_path / "neg"), "--steps", bad]) == 2
        assert "--steps must be" in capsys.readouterr().err
    with pytest.raises(ValueError, match="n_steps must be >= 0 steps, got -5"):
        run_standalone(SingleSphereSetup(grain_voxels=12), tmp_path / "neg", n_steps=-5)
    assert not (tmp_path / "neg").exists()


@pytest.mark.yade
@pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')")
def test_steps_zero_runs_no_step_in_yade_too(tmp_path):
    out = tmp_path / "zero"
    proc = subprocess.run([sys.executable, "-m", "idem_yade", "run", "single-sphere", "--engine", "yade", "--out",
                           str(out), "--steps", "0", *SMALL], cwd=ROOT, env=_env(), capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert analysis.load_timeseries(out)["step"].tolist() == [0]
    assert analysis.load_params(out)["engine"] == "yade"


# ---------------------------------------------------------------------------------------
# 7. a duplicate seed in sweep
# ---------------------------------------------------------------------------------------


def test_a_duplicate_sweep_seed_is_refused_up_front(tmp_path, capsys):
    out = tmp_path / "study"
    assert cli.main(["sweep", "three-particle", "--out", str(out), "--orientation-seeds", "0", "0",
                     "--workers", "0", "--steps", "10"]) == 2
    assert "0 is given twice" in capsys.readouterr().err and not out.exists()
    from idem_yade.ensemble import orientation_study

    with pytest.raises(ValueError, match=r"distinct .*\[1\] given more than once"):
        orientation_study("three-particle", out, seeds=[1, 2, 1], n_steps=10, workers=0)
    with pytest.raises(ValueError, match="grain_voxels"):  # every member's parameters, before the first run
        orientation_study("three-particle", out, seeds=[1, 2], params={"grain_voxels": "nan"}, n_steps=10, workers=0)
    assert not out.exists()


# ---------------------------------------------------------------------------------------
# 8. interrupts, the walls of the standalone host, the Dockerfile
# ---------------------------------------------------------------------------------------


def _interrupt_when_checkpointed(cmd, out, sig):
    """Start ``cmd``, send ``sig`` once ``out/checkpoint.h5`` exists, return (exit code, stdout, stderr)."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (out / "checkpoint.h5").is_file():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no checkpoint in 300 s"
            time.sleep(0.05)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:  # pragma: no cover (only if the test failed)
            proc.kill()
    return proc.returncode, stdout, stderr


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_standalone_interrupt_writes_a_checkpoint_and_exits_with_the_signals_code(tmp_path, sig, code):
    out = tmp_path / "run"
    rc, _, err = _interrupt_when_checkpointed(
        [sys.executable, "-m", "idem_yade", "run", "single-sphere", "--out", str(out), "--steps", "5000000",
         "--param", "top_velocity", "0.01", "--checkpoint-every", "200", *SMALL], out, sig)  # 0.05 mm: in the gap
    assert rc == code, err[-2000:]
    assert f"idem-yade resume {out}" in err
    with h5py.File(out / "checkpoint.h5", "r") as f:
        step = int(f.attrs["step"])
    assert step > 0 and analysis.load_timeseries(out)["step"][-1] <= step


@pytest.mark.yade
@pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')")
def test_yade_sigint_exits_130_after_a_checkpoint(tmp_path):
    out = tmp_path / "run"
    rc, stdout, err = _interrupt_when_checkpointed(
        [YADE, "-n", "-x", str(ROOT / "yade_scripts" / "single_sphere.py"), f"out={out}", "grain_voxels=12",
         "max_steps=5000000", "top_velocity=0.01", "checkpoint_every=200", "shape=none", "output_every=200",
         "vtk_every=400"],
        out, signal.SIGINT)
    assert rc == 130, stdout[-2000:] + err[-2000:]
    assert "resume=1" in err
    with h5py.File(out / "checkpoint.h5", "r") as f:
        assert int(f.attrs["step"]) > 0 and f.attrs["engine"] == "yade"


def test_standalone_wall_state_moves_without_a_prior_sync():
    setup = SingleSphereSetup(grain_voxels=12)
    host = StandaloneHost(setup.build())
    ids, start, *_ = host.wall_state()
    host.advance(1000, want_details=False)
    ids, pos, normal, vel, force = host.wall_state()  # nothing else synced the engine
    top = ids.index(host.top_wall)
    # 1000 steps of v dt added to a ~1 mm coordinate: each addition rounds by <= half an ulp (1.1e-19 m)
    np.testing.assert_allclose(pos[top] - start[top], vel[top] * 1000 * setup.dt, rtol=0,
                               atol=1000 * float(np.spacing(abs(start[top]).max())))
    assert pos[top][2] < start[top][2]


def test_dockerfile_header_runs_the_tests_from_the_repository_copy():
    text = (ROOT / "docker" / "Dockerfile").read_text()
    workdir = re.findall(r"^WORKDIR (\S+)", text, flags=re.M)
    assert workdir[-1] == "/work"  # the image starts in /work, not in the repository
    line = next(ln for ln in text.splitlines() if ln.startswith("#") and "run_tests.sh" in ln)
    assert "-w /opt/idem_yade" in line and workdir[0] == "/opt/idem_yade"
    assert "-w /opt/idem_yade" in (ROOT / "docker" / "README.md").read_text()


def test_the_memory_estimate_grows_as_the_cube_of_the_resolution():
    # the estimate grows with the image's resolution as (voxels across)^3
    a, b = (ThreeParticleSetup(grain_voxels=g).memory_estimate() for g in (64, 128))
    assert 5.0 < b / a < 8.5
    assert math.isfinite(a) and setups.BYTES_PER_GRID_VOXEL["transient"] > setups.BYTES_PER_GRID_VOXEL["kept"]
