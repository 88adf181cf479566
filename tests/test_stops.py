"""Stops, operating-system errors and impossible input (issue 26).

- signals through the ``idem-yade`` wrapper reach its YADE child, which checkpoints and
  exits 143 (SIGTERM) or 130 (SIGINT), the wrapper's code too, and no YADE process is left;
- an unwritable output folder is refused before any work, in one line naming it (CLI and
  YADE scripts); a file-size limit hit mid-run (the stand-in for a full disk) gives one
  line naming the file, no segmentation fault, and the outputs as documented;
- a wall that jumps more than 0.05 of the smallest grain in a step and a travel beyond
  the walls' gap are refused before the first step; a run longer than a day is warned about;
- an imaged grain under 3 voxels across is refused with its size; labels dropped from an
  image are one WARNING with their count and ids;
- an oedometer's packing keeps its progress beside its output folder without ``pack_file``.
"""

import logging
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from idem_yade import cli
from idem_yade.experiments.setups import ThreeParticleSetup
from idem_yade.particles import grains
from idem_yade.particles.labels import label_masks
from idem_yade.particles.particle import MIN_VOXELS_ACROSS, ImageParticle, voxels_across
from idem_yade.results._oserrors import WriteError, require_writable, write_error
from idem_yade.runner import sanity

ROOT = Path(__file__).resolve().parents[1]
YADE = shutil.which("yade")
needs_yade = pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')")

#: a short three-particle run: 16-voxel grains (a few seconds to build)
SMALL = ["--param", "grain_voxels", "16"]


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    return env


def _processes_naming(text):
    """Pids of the processes (other than this one) whose command line contains ``text``."""
    found = []
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) == os.getpid():
            continue
        try:
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            found.append(int(d))
    return found


def _signal_when_stepping(cmd, signum, timeout=600):
    """Start ``cmd``, send ``signum`` once it prints a progress line; returns (exit code, output)."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    t_end = time.monotonic() + timeout
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("step "):
            proc.send_signal(signum)
            break
        assert time.monotonic() < t_end, "".join(lines)
    rest, _ = proc.communicate(timeout=timeout)
    return proc.returncode, "".join(lines) + rest


# ---------------------------------------------------------------------------------------
# 1. signals through the wrapper
# ---------------------------------------------------------------------------------------


@pytest.mark.yade
@pytest.mark.slow
@needs_yade
def test_sigterm_and_sigint_reach_the_yade_child_which_checkpoints_and_leaves_no_process(tmp_path):
    import h5py

    out = tmp_path / "tp"
    cli_cmd = [sys.executable, "-m", "idem_yade"]
    code, text = _signal_when_stepping(cli_cmd + ["run", "three-particle", "--engine", "yade", "--out", str(out),
                                                  "--steps", "400000", "--checkpoint-seconds", "none", *SMALL],
                                       signal.SIGTERM)
    assert code == 143, text[-3000:]
    assert "interrupted by SIGTERM" in text
    with h5py.File(out / "checkpoint.h5", "r") as f:  # written at the signal: no other checkpoint was due
        first = int(f.attrs["step"])
    assert first > 0
    time.sleep(0.5)
    assert _processes_naming(str(out)) == []  # no orphaned YADE
    code, text = _signal_when_stepping(cli_cmd + ["resume", str(out)], signal.SIGINT)
    assert code == 130, text[-3000:]
    assert "interrupted by SIGINT" in text
    with h5py.File(out / "checkpoint.h5", "r") as f:
        assert int(f.attrs["step"]) > first  # the resumed run went on, then checkpointed at the signal
    time.sleep(0.5)
    assert _processes_naming(str(out)) == []


def test_the_wrapper_returns_128_plus_the_signal_of_a_child_killed_by_it(tmp_path):
    from idem_yade.runner.assembly import _call_yade

    code = _call_yade([sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"])
    assert code == 128 + signal.SIGKILL
    assert _call_yade([sys.executable, "-c", "raise SystemExit(7)"]) == 7


# ---------------------------------------------------------------------------------------
# 2. operating-system errors
# ---------------------------------------------------------------------------------------


def _unwritable(tmp_path):
    """Folders no file can be created in: /sys (also for root), and a read-only one when not root."""
    out = [Path("/sys/idem_yade_test")]
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        out.append(ro / "run")
    return out


def test_an_unwritable_output_folder_is_refused_before_any_work_in_one_line(tmp_path, capsys):
    for out in _unwritable(tmp_path):
        with pytest.raises(WriteError, match=f"cannot write {out.parent}"):
            require_writable(out)
        code = cli.main(["run", "three-particle", "--out", str(out), "--steps", "10", *SMALL])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 1
        assert len(err) == 1 and err[0].startswith("idem-yade run: error: cannot write ") and str(out.parent) in err[0]
        assert "Traceback" not in err[0] and not out.exists()


def test_write_error_reads_hdf5s_report_of_a_failed_write():
    text = ("Unable to flush file's cached information (file write failed: time = Tue Dec 22 10:47:21 2026\n, "
            "filename = '/x/timeseries.h5', file descriptor = 3, errno = 28, error message = 'No space left on "
            "device', buf = 0x2f743b58, total write size = 32768)")
    err = write_error(RuntimeError(text), Path("/x/timeseries.h5"))
    assert isinstance(err, OSError) and err.errno == 28
    assert str(err).startswith("cannot write /x/timeseries.h5: No space left on device")
    assert "\n" not in str(err)
    assert write_error(RuntimeError("another bug"), Path("/x")) is None
    err = write_error(PermissionError(13, "Permission denied", "/y/vtk/a.vtu"), Path("/y"))
    assert str(err) == "cannot write /y/vtk/a.vtu: Permission denied"


def _limited(limit):
    def pre():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # then a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return pre


def _run_limited(args, limit, tmp_path):
    return subprocess.run([sys.executable, "-m", "idem_yade", *map(str, args)], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=900, preexec_fn=_limited(limit))


@pytest.mark.slow
def test_a_file_size_limit_mid_overwrite_gives_one_line_no_segfault_and_keeps_the_old_run(tmp_path):
    out = tmp_path / "tp"
    out.mkdir()
    (out / "notes.txt").write_text("the user's own file")  # a non-empty folder: the run is staged beside it
    proc = _run_limited(["run", "three-particle", "--out", out, "--steps", "300", "--overwrite", *SMALL],
                        200_000, tmp_path)
    assert proc.returncode == 1, proc.stderr[-3000:]  # not 139 (a segmentation fault in HDF5's clean-up)
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1, proc.stderr[-3000:]
    assert err[0].startswith(f"idem-yade run: error: cannot write {tmp_path / '.tp.partial'}")
    assert "File too large" in err[0] and "the previous run in" in err[0]
    assert not (tmp_path / ".tp.partial").exists()  # a failed overwrite is discarded ...
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]  # ... and the old folder is as it was


#: the CLI in a process that gets a 400 kB file-size limit right after its first checkpoint
_LIMIT_AFTER_CHECKPOINT = """
import resource, signal, sys
from idem_yade.results import checkpoint as ck
first = ck.Checkpointer.write
def write(self, state, step, time=None):
    path = first(self, state, step, time)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (400_000, 400_000))
    return path
ck.Checkpointer.write = write
from idem_yade import cli
sys.exit(cli.main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_a_file_size_limit_mid_run_keeps_the_last_checkpoint_and_the_run_resumes(tmp_path):
    import h5py

    from idem_yade.results import analysis

    out = tmp_path / "tp"
    args = ["run", "three-particle", "--out", out, "--steps", "3000", "--checkpoint-every", "500", *SMALL,
            "--param", "output_every", "20", "--param", "vtk_every", "100000"]
    proc = subprocess.run([sys.executable, "-c", _LIMIT_AFTER_CHECKPOINT, *map(str, args)], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 1, proc.stderr[-3000:]
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"idem-yade run: error: cannot write {out}"), proc.stderr[-3000:]
    assert "File too large" in err[0] and f"its last checkpoint in {out / 'checkpoint.h5'}" in err[0]
    with h5py.File(out / "checkpoint.h5", "r") as f:
        step = int(f.attrs["step"])
    assert 0 < step < 3000
    assert not list(out.glob("*.tmp"))  # no half-written checkpoint left
    # with the limit gone, the run resumes from that checkpoint to its end
    proc = subprocess.run([sys.executable, "-m", "idem_yade", "resume", str(out)], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert analysis.load_timeseries(out)["step"][-1] == 3000


# ---------------------------------------------------------------------------------------
# 3. physical sanity before the first step
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def column():
    setup = ThreeParticleSetup(grain_voxels=16)
    return setup, setup.build()


def test_a_wall_jumping_more_than_a_twentieth_of_the_smallest_grain_is_refused(column):
    setup, scene = column
    d_min = min(b.particle.equivalent_diameter for b in scene.bodies.values())
    v = 0.06 * d_min / setup.dt  # 0.06 of the smallest grain a step
    fast = ThreeParticleSetup(grain_voxels=16, top_velocity=v, target_displacement=1e-4)
    with pytest.raises(ValueError, match=r"moves .* in one step .*0\.06 of the smallest grain.*allow_fast_wall=True"):
        sanity.check_loading(fast, scene, 10)
    sanity.check_loading(fast, scene, 10, allow_fast_wall=True)
    ok = ThreeParticleSetup(grain_voxels=16, top_velocity=0.04 * d_min / setup.dt, target_displacement=1e-4)
    sanity.check_loading(ok, scene, 10)


def test_a_travel_beyond_the_walls_gap_is_refused(column):
    setup, scene = column
    top, bottom = scene.walls[scene.top_wall], scene.walls[scene.bottom_wall]
    gap = float(top.point[2] - bottom.point[2])
    far = ThreeParticleSetup(grain_voxels=16, target_displacement=1.0)  # the 1 m in a 2.5 mm box
    with pytest.raises(ValueError, match=f"travel target_displacement 1 m, at least the {gap:.4g} m gap"):
        sanity.check_loading(far, scene, None)
    n = int(gap / (setup.top_velocity * setup.dt)) + 1
    with pytest.raises(ValueError, match="walls would cross"):
        sanity.check_loading(setup, scene, n)
    sanity.check_loading(setup, scene, None)  # the paper's 0.4 mm


def test_a_run_longer_than_a_day_is_warned_about_with_its_numbers(column, caplog):
    setup, scene = column
    with caplog.at_level(logging.WARNING, logger="idem_yade.runner.sanity"):
        est = sanity.check_loading(setup, scene, 200_000, seconds_per_step=1.0)
    assert est == pytest.approx(200_000.0)
    (rec,) = caplog.records
    assert "200,000 steps" in rec.getMessage() and "2.3 days" in rec.getMessage() and "measured" in rec.getMessage()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="idem_yade.runner.sanity"):
        sanity.check_loading(setup, scene, 1000)  # 1000 steps at the assumed 20 µs: no warning
    assert caplog.records == []


def test_the_cli_refuses_a_fast_wall_before_writing_anything(tmp_path, capsys):
    out = tmp_path / "fast"
    code = cli.main(["run", "single-sphere", "--out", str(out), "--param", "grain_voxels", "12",
                     "--param", "top_velocity", "1e6"])
    err = capsys.readouterr().err
    assert code == 1 and "--allow-fast-wall" in err and "top_velocity 1e+06 m/s" in err
    assert not out.exists()


# ---------------------------------------------------------------------------------------
# 4. grains too small to resolve
# ---------------------------------------------------------------------------------------


def test_voxels_across_is_the_thinnest_extent():
    assert voxels_across(np.ones((1, 1, 1), bool)) == 1.0
    assert voxels_across(np.ones((20, 20, 3), bool)) == 3.0
    assert voxels_across(np.ones((5, 5, 5), bool)) == 5.0  # a cube, whatever its (isotropic) principal axes
    ball = grains.sphere(10)
    assert 9.0 <= voxels_across(ball) <= 11.0
    rod = np.zeros((30, 30, 30), bool)  # a diagonal rod 2 voxels thick: 2 across, not its bounding box's 30
    for k in range(28):
        rod[k:k + 2, k:k + 2, 14:16] = True
    assert voxels_across(rod) <= 3.5


def test_a_grain_under_three_voxels_across_is_refused_with_its_size():
    assert MIN_VOXELS_ACROSS == 3
    with pytest.raises(ValueError, match=r"too small to resolve: 1 voxels across .*\(1 voxels, 1e-05 m"):
        ImageParticle.from_mask(np.ones((1, 1, 1), bool), 1e-5, density=2650.0)
    with pytest.raises(ValueError, match="2 voxels across"):
        ImageParticle.from_mask(np.ones((20, 20, 2), bool), 1e-5, density=2650.0)
    p = ImageParticle.from_mask(np.ones((20, 20, 3), bool), 1e-5, density=2650.0)
    assert p.n_voxels == 1200
    # a fragment (parent given) is sized by the breakage's minimum fragment, not this floor
    q = ImageParticle.from_mask(np.ones((4, 4, 1), bool), 1e-5, density=2650.0, parent=p)
    assert q.n_voxels == 16


def test_labels_dropped_from_an_image_are_one_warning_with_count_and_ids(caplog):
    lab = np.zeros((30, 30, 30), np.int32)
    lab[2:12, 2:12, 2:12] = 1
    lab[15, 15, 15] = 2
    lab[20:22, 20, 20] = 3
    lab[16:26, 16:26, 2:12] = 4
    with caplog.at_level(logging.INFO, logger="idem_yade.particles.labels"):
        kept = label_masks(lab, min_voxels=64)
    assert [g.label for g in kept] == [1, 4]
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    text = warnings[0].getMessage()
    assert text.startswith("2 labels") and "min_voxels = 64" in text and "2 (1 voxels), 3 (2 voxels)" in text


# ---------------------------------------------------------------------------------------
# 5. an oedometer's packing without pack_file
# ---------------------------------------------------------------------------------------


class _Stop(Exception):
    pass


@pytest.mark.slow
def test_a_packing_without_pack_file_keeps_its_progress_beside_the_output_folder(tmp_path, monkeypatch):
    from idem_yade.experiments import packing
    from idem_yade.experiments.oedometer import OedometerSetup
    from idem_yade.runner.assembly import build_scene, packing_progress_path

    setup = OedometerSetup(n_grains=8, grain_voxels=10, uniformity=1.15, porosity=0.45, packing_friction=0.3,
                           porosity_tolerance=0.05, min_fragment_voxels=8)
    assert not setup.pack_file
    monkeypatch.setattr(packing, "CHECKPOINT_SECONDS", 0.0)
    seen = []

    def stop(v):
        seen.append(v["steps"])
        raise _Stop()

    monkeypatch.setattr(packing, "_AFTER_CHECKPOINT", stop)
    out = tmp_path / "runs" / "oed"
    with pytest.raises(_Stop):
        build_scene(setup, out)
    progress = packing_progress_path(out)
    assert progress == tmp_path / "runs" / ".oed.packing.h5" and progress.is_file()
    assert not out.exists()  # the output folder itself waits for the checks
    after = []
    monkeypatch.setattr(packing, "_AFTER_CHECKPOINT", lambda v: after.append(v["steps"]))
    scene = build_scene(setup, out)
    assert after and after[0] > seen[0] > 0  # went on from the progress file
    assert not progress.exists() and len(scene.bodies) == 8


# ---------------------------------------------------------------------------------------
# YADE scripts: one line, the traceback in a log file, overwrite=1
# ---------------------------------------------------------------------------------------


@pytest.mark.yade
@needs_yade
def test_yade_script_errors_are_one_line_with_the_traceback_in_a_log(tmp_path):
    script = str(ROOT / "yade_scripts" / "single_sphere.py")
    out = tmp_path / "taken"
    out.mkdir()
    (out / "x").write_text("")
    for args, want in (([f"out={out}"], "exists and is not empty; choose another one or pass overwrite=1 "),
                       (["out=/sys/idem_yade_test"], "cannot write /sys: ")):
        proc = subprocess.run([YADE, "-n", "-x", script, "grain_voxels=12", "max_steps=0", *args], cwd=tmp_path,
                              env=_env(), capture_output=True, text=True, timeout=300)
        assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
        mine = [ln for ln in proc.stderr.splitlines() if ln.startswith("[idem_yade]")]
        assert len(mine) == 1 and want in mine[0] and "debug=1" in mine[0], proc.stderr[-2000:]
        assert "Traceback" not in proc.stderr and "overwrite=True" not in proc.stderr
        log_path = mine[0].split("(traceback in ")[1].split(";")[0]
        assert "Traceback (most recent call last)" in Path(log_path).read_text()


_BOUNDS_CHILD = """
import json, sys
sys.path.insert(0, {root!r})
from idem_yade.runner.yade_script import main
main("three_particle", ["grain_voxels=16", "max_steps=40", "motion=engine", "out=", "progress_seconds=1000"])
from yade import O
rows = []
for b in O.bodies:
    if b.bound is None:
        rows.append(dict(id=b.id, bound=None))
    else:
        rows.append(dict(id=b.id, wall=b.shape.__class__.__name__ == "Wall", pos=list(b.state.pos),
                         lo=list(b.bound.min), hi=list(b.bound.max)))
json.dump(dict(iter=O.iter, rows=rows), open({out!r}, "w"))
"""


@pytest.mark.yade
@needs_yade
def test_engine_motion_gives_yade_its_bounds(tmp_path):
    import json

    out = tmp_path / "bounds.json"
    script = tmp_path / "child.py"
    script.write_text(_BOUNDS_CHILD.format(root=str(ROOT), out=str(out)))
    proc = subprocess.run([YADE, "-n", "-x", str(script)], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0 and out.exists(), proc.stdout[-2000:] + proc.stderr[-2000:]
    r = json.loads(out.read_text())
    grains = [row for row in r["rows"] if not row.get("wall")]
    assert len(grains) == 3 and all(row.get("lo") is not None for row in r["rows"])  # grains and walls
    for row in grains:  # each grain's box holds its centre, and is about a grain (0.75 mm) wide
        lo, hi, pos = (np.array(row[k]) for k in ("lo", "hi", "pos"))
        assert np.all(lo < pos) and np.all(pos < hi)
        assert np.all((hi - lo > 0.3e-3) & (hi - lo < 2.0e-3))


@pytest.mark.yade
@needs_yade
def test_a_file_size_limit_in_a_yade_script_gives_one_line_and_discards_the_overwrite(tmp_path):
    out = tmp_path / "old"
    out.mkdir()
    (out / "notes.txt").write_text("the user's own file")
    proc = subprocess.run([YADE, "-n", "-x", str(ROOT / "yade_scripts" / "three_particle.py"), f"out={out}",
                           "grain_voxels=16", "max_steps=300", "overwrite=1"], cwd=tmp_path, env=_env(),
                          capture_output=True, text=True, timeout=600, preexec_fn=_limited(200_000))
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]  # not 139
    mine = [ln for ln in proc.stderr.splitlines() if ln.startswith("[idem_yade]")]
    assert len(mine) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert f"cannot write {tmp_path / '.old.partial' / 'timeseries.h5'}: File too large" in mine[0]
    assert f"the failed overwrite was discarded; the previous run in {out} is unchanged" in mine[0]
    assert not (tmp_path / ".old.partial").exists() and (out / "notes.txt").read_text() == "the user's own file"
