"""Your own grain between plates (PlatesSetup): a grain image crushed to its first fracture, from Python,
the command line and YADE; bad images refused with the value; the units of every output."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest

import idem_yade as iy
from idem_yade import cli
from idem_yade.experiments.plates import MIN_GRAIN_VOXELS, PlatesSetup
from idem_yade.experiments.setups import SingleSphereSetup, setup_from_dict
from idem_yade.particles import grains
from idem_yade.results import analysis
from idem_yade.results.output import UNITS, VTK_UNITS

ROOT = Path(__file__).resolve().parents[1]
YADE = shutil.which("yade")

#: An angular grain of 16 voxels across (its volume-equivalent diameter 0.75 mm at this
#: voxel size), weak enough (5 MPa) to split within N_STEPS: the first fracture, measured,
#: is at step 12,200.
VOXEL = 0.75e-3 / 16
RUN = dict(voxel_size=VOXEL, strength=5e6, min_fragment_voxels=16, output_every=200, vtk_every=2000)
N_STEPS = 13000


@pytest.fixture(scope="module")
def grain_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("grain") / "grain.npy"
    np.save(path, grains.angular_grain(16, angularity=0.6, elongation=1.25, seed=7))
    return path


@pytest.fixture(scope="module")
def crushed(grain_file, tmp_path_factory):
    """iy.run of the grain to its first fracture (the plots on, as the CLI makes them)."""
    out = tmp_path_factory.mktemp("plates") / "run"
    setup = PlatesSetup(grain_image=str(grain_file), **RUN)
    sim = iy.run(setup, out, n_steps=N_STEPS, progress=False)
    return setup, sim, out


def test_the_image_sets_the_grain_its_size_and_resolution(grain_file):
    m = np.load(grain_file)
    s = PlatesSetup(grain_image=str(grain_file), voxel_size=VOXEL)
    d = (6.0 * m.sum() / np.pi) ** (1 / 3) * VOXEL
    assert s.diameter == pytest.approx(d, rel=1e-12)
    assert s.grain_voxels == round(d / VOXEL) and s.grain_voxel_size == VOXEL  # as imaged
    mask, h = s.grain_mask()
    assert h == VOXEL and mask.sum() == m.sum()
    # the same count given again (a resumed run's parameters) keeps the image as it is
    again = setup_from_dict("plates", {k: str(v) for k, v in s.to_dict().items()
                                       if k not in ("experiment", "n_steps", "name") and v is not None})
    assert again == s and again.grain_voxel_size == VOXEL
    # resampled to 24 voxels across: the grain keeps its size (to a voxel) on a finer grid
    fine = PlatesSetup(grain_image=str(grain_file), voxel_size=VOXEL, grain_voxels=24)
    mask, h = fine.grain_mask()
    assert h == pytest.approx(d / 24, rel=1e-12)
    assert (6.0 * mask.sum() / np.pi) ** (1 / 3) == pytest.approx(24, abs=1.0)
    assert fine.diameter == s.diameter


def test_the_grain_is_placed_between_the_plates_as_the_sphere_is(grain_file):
    """PlatesSetup hands its grain to SingleSphereSetup.build: the same scene as the sphere set-up given it."""
    s = PlatesSetup(grain_image=str(grain_file), voxel_size=VOXEL)
    scene = s.build()
    (body,) = scene.bodies.values()
    twin = SingleSphereSetup(diameter=s.diameter, strength=s.strength).build(particles=[body.particle])
    (tb,) = twin.bodies.values()
    assert np.array_equal(body.pos, tb.pos) and np.array_equal(body.quat, tb.quat)
    for wid, w in scene.walls.items():
        assert np.array_equal(w.point, twin.walls[wid].point) and np.array_equal(w.normal, twin.walls[wid].normal)
    z = (body.pos + body.particle.nodes)[:, 2]
    # at rest from the start (issue 28): the lowest node on the bottom plate (z = 0), the top plate on the highest
    assert abs(z.min()) <= 1e-9 * VOXEL
    tops = [w.point[2] for w in scene.walls.values() if w.normal[2] < 0]
    assert len(tops) == 1 and abs(tops[0] - z.max()) <= 1e-9 * VOXEL


def test_a_real_looking_grain_is_crushed_to_its_first_fracture(crushed):
    setup, sim, out = crushed
    assert len(sim.events) >= 1
    first = sim.events[0]
    assert first.parent == 0 and len(first.fragments) >= 2
    ts = analysis.load_timeseries(out)
    assert ts["grain_count"][-1] >= 2 and ts["top_force"].max() > 0.0
    m = ts["mass_total"] + ts["fines_mass"]
    np.testing.assert_allclose(m, m[0], rtol=1e-12, atol=0)
    # iy.run writes the figures as the command does
    pngs = {p.name for p in (out / "plots").glob("*.png")}
    assert {"force_displacement.png", "grain_count_mass_fraction.png"} <= pngs


def test_every_dataset_of_the_time_series_has_units(crushed):
    _, _, out = crushed
    seen, missing = [], []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            seen.append(name)
            if not isinstance(obj.attrs.get("units"), str) or not obj.attrs["units"]:
                missing.append(name)

    with h5py.File(out / "timeseries.h5", "r") as f:
        f.visititems(visit)
        assert f["series/top_force"].attrs["units"] == "N" and f["grains/pos"].attrs["units"] == "m"
        assert f["events/sigma_v"].attrs["units"] == "Pa" and f["shapes/roughness"].attrs["units"] == "1/m"
        groups = set(f)
    assert {"series", "grains", "contacts", "events", "shapes"} <= groups
    assert len(seen) > 80 and missing == []
    assert all(set(cols) for cols in UNITS.values())


def test_every_vtk_field_has_its_units_in_the_field_data(crushed):
    _, _, out = crushed
    frames = sorted((out / "vtk").glob("grains_*.vtu"))
    assert frames
    m = meshio.read(frames[-1])
    units = {name.split(" [")[0]: bytes(a.astype(np.uint8)).decode("utf-8") for name, a in m.field_data.items()}
    assert set(m.point_data) | set(m.cell_data) | {"points"} <= set(units)
    assert units["velocity"] == "m/s" and units["angular_velocity"] == "rad/s" and units["points"] == "m"
    assert all(units[k] == VTK_UNITS[k] for k in units)
    assert all(f"{k} [{u}]" in m.field_data for k, u in units.items())  # what ParaView lists


@pytest.mark.parametrize("kind", ["missing", "non_binary", "empty", "tiny", "zero_voxel", "negative_voxel",
                                  "no_image"])
def test_bad_input_is_refused_with_the_value(tmp_path, grain_file, kind):
    path = tmp_path / "g.npy"
    kw = dict(grain_image=str(grain_file), voxel_size=VOXEL)
    if kind == "missing":
        kw["grain_image"] = str(tmp_path / "nowhere.npy")
        err, text = FileNotFoundError, "nowhere.npy"
    elif kind == "non_binary":
        np.save(path, np.random.default_rng(0).integers(0, 7, (20, 20, 20)))
        kw["grain_image"] = str(path)
        err, text = ValueError, "not a binary image: 7 distinct values"
    elif kind == "empty":
        np.save(path, np.zeros((20, 20, 20), dtype=bool))
        kw["grain_image"] = str(path)
        err, text = ValueError, "empty"
    elif kind == "tiny":
        np.save(path, grains.sphere(6))
        kw["grain_image"] = str(path)
        err, text = ValueError, f"it needs at least {MIN_GRAIN_VOXELS}"
    elif kind == "zero_voxel":
        kw["voxel_size"] = 0.0
        err, text = ValueError, "voxel_size must be the edge of a voxel of grain_image, a length > 0 m, got 0.0"
    elif kind == "negative_voxel":
        kw["voxel_size"] = -1e-5
        err, text = ValueError, "got -1e-05"
    else:
        kw["grain_image"] = ""
        err, text = ValueError, "grain_image must be the path of a grain image"
    with pytest.raises(err, match=text.replace("(", r"\(").replace(")", r"\)")):
        PlatesSetup(**kw)


def test_the_command_line_refuses_a_bad_voxel_size_in_one_line(grain_file, tmp_path, capsys):
    code = cli.main(["run", "plates", "--param", "grain_image", str(grain_file), "--param", "voxel_size", "-1e-5",
                     "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 1 and "voxel_size" in err and "-1e-05" in err and not (tmp_path / "o").exists()


def test_the_command_runs_your_grain(grain_file, tmp_path):
    """``idem-yade run plates --param grain_image … --param voxel_size …`` (short: no fracture yet)."""
    out = tmp_path / "cli"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "idem_yade", "run", "plates", "--param", "grain_image",
                           str(grain_file), "--param", "voxel_size", repr(VOXEL), "--steps", "400", "--out",
                           str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert analysis.load_timeseries(out)["step"][-1] == 400
    assert (out / "plots" / "force_displacement.png").is_file()


@pytest.mark.yade
@pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')")
def test_the_yade_script_runs_your_grain(grain_file, tmp_path):
    out = tmp_path / "yade"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    proc = subprocess.run([YADE, "-n", "-x", str(ROOT / "yade_scripts" / "plates.py"), f"grain_image={grain_file}",
                           f"voxel_size={VOXEL!r}", "max_steps=400", "shape=none", "plots=0", f"out={out}"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ts = analysis.load_timeseries(out)
    assert ts["step"][-1] == 400 and ts["grain_count"][-1] == 1
    assert not (out / "plots").exists()  # plots=0
    with h5py.File(out / "timeseries.h5", "r") as f:
        assert f["series/top_displacement"].attrs["units"] == "m"


@pytest.mark.yade
@pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')")
def test_a_yade_run_of_your_grain_killed_after_a_checkpoint_resumes(grain_file, tmp_path):
    """``idem-yade resume`` of a YADE-hosted plates run: the script goes on from the checkpoint without the
    grain_image on its command line (the run's own set-up), and refuses a changed parameter."""
    out = tmp_path / "killed"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    args = dict(experiment="plates", grain_image=grain_file, voxel_size=repr(VOXEL), strength="5e6",
                output_every="250", vtk_every="1000", max_steps="1500", checkpoint_every="500", shape="none", plots="0")
    proc = subprocess.run([YADE, "-n", "-x", str(ROOT / "tests" / "run_and_kill.py"), "yade", "1000", str(out),
                           *(f"{k}={v}" for k, v in args.items())], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == -9, proc.stdout[-3000:] + proc.stderr[-3000:]
    changed = subprocess.run([YADE, "-n", "-x", str(ROOT / "yade_scripts" / "plates.py"), f"out={out}", "resume=1",
                              "strength=6e6"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert changed.returncode != 0 and "strength=6000000.0" in changed.stdout + changed.stderr
    proc = subprocess.run([sys.executable, "-m", "idem_yade", "resume", str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "at step 1,000" in proc.stdout
    steps = analysis.load_timeseries(out)["step"]
    assert steps[-1] == 1500 and np.all(np.diff(steps) == 250)
