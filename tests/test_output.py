"""Recorder outputs: HDF5 layout and robustness, VTK surfaces and the ParaView collection."""

import functools
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest

from idem_yade.results import analysis
from idem_yade.results.output import Recorder, Snapshot
from idem_yade.particles.particle import ImageParticle

ROOT = Path(__file__).resolve().parents[1]
VOXEL = 3.0e-5  # m
RHO = 2650.0
N_VOX = 16  # mask edge; sphere radius 7 voxels → d ≈ 0.42 mm
BOTTOM, TOP = 100, 101  # wall ids
DOMAIN = [[-3e-4, -3e-4, 0.0], [3e-4, 3e-4, 1.0e-3]]
RATE = 0.4  # m/s, top-wall speed of the fake run
DT_OUT = 1.0e-5  # s between its outputs
SPIN = 2.0e3  # rad/s, grain 1 about z
STIFF = 5.0e5  # N/m, force per top-wall displacement before the breakage


def _sphere_mask(n=N_VOX):
    x = np.indices((n, n, n)) - (n - 1) / 2.0
    return np.sum(x * x, axis=0) <= (n / 2.0 - 1.0) ** 2


@functools.lru_cache(maxsize=None)
def fake_particles():
    """Two spheres (ids 0, 1) and the two halves of sphere 0 (ids 2, 3), sharing 0's grid frame."""
    m = _sphere_mask()
    lower = m.copy()
    lower[:, :, N_VOX // 2:] = False
    upper = m & ~lower
    sphere = ImageParticle.from_mask(m, VOXEL, density=RHO)
    return {
        0: sphere,
        1: ImageParticle.from_mask(m, VOXEL, density=RHO),
        2: ImageParticle.from_mask(upper, VOXEL, density=RHO, largest_component=True),
        3: ImageParticle.from_mask(lower, VOXEL, density=RHO, largest_component=True),
    }


def axes_quat(axes):
    """(w, x, y, z) of the rotation matrix ``axes`` (trace > -1 branch is enough here)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.array(axes)).as_quat()
    return np.array([w, x, y, z])


def quat_z(angle):
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def fake_run(out_dir, *, n_out=12, break_at=6, spin=SPIN, params=None, vtk_every=1, orientation=0.0):
    """A small fake compression: two stacked spheres, the top wall moving down, sphere 0 splitting.

    Grain 1 spins about z at ``spin`` rad/s; the force rises linearly and drops at the
    breakage. Returns a dict of what was fed (for the tests to compare with).
    """
    parts = fake_particles()
    dt_out, rate = DT_OUT, RATE
    p0 = parts[0]
    # orientation of a particle whose body frame is its principal frame, grid aligned with world
    q_axes = {gid: axes_quat(parts[gid].axes) for gid in parts}
    pos0 = {0: np.array([0.0, 0.0, 2.5e-4]), 1: np.array([0.0, 0.0, 7.0e-4])}
    params = dict({"sigma_B": 45e6, "kn": 7e6, "mu": 0.4, "dt": 1e-9, "loading_rate": rate,
                   "domain": DOMAIN, "orientation": orientation}, **(params or {}))
    fed = {"steps": [], "times": [], "top_force": [], "events": []}
    with Recorder(out_dir, params=params, h5_every=1, vtk_every=vtk_every) as rec:
        for k in range(n_out):
            step, t = 1000 * k, k * dt_out
            disp = rate * t
            broken = k >= break_at
            rot1 = analysis.quat_multiply(quat_z(spin * t), q_axes[1])
            grains = []  # (id, original, parent, gen, pos, quat, vel, angvel)
            if not broken:
                grains.append((0, 0, -1, 0, pos0[0], q_axes[0], np.zeros(3), np.zeros(3)))
            else:
                for fid in (2, 3):
                    f = parts[fid]
                    # fragment centroid in the world (grids aligned with the world, parent not rotated)
                    off = f.centroid - p0.centroid
                    grains.append((fid, 0, 0, 1, pos0[0] + off, q_axes[fid], np.zeros(3), np.zeros(3)))
            grains.append((1, 1, -1, 0, pos0[1] + np.array([0, 0, -0.5 * disp]), rot1,
                           np.array([0, 0, -0.5 * rate]), np.array([0, 0, spin])))
            ids = [g[0] for g in grains]
            force = STIFF * disp if not broken else 0.3 * STIFF * disp  # N
            pairs = [[1, ids[0]], [1, TOP], [ids[-2] if broken else 0, BOTTOM]]
            cforce = [[0, 0, -force], [0, 0, -force], [0, 0, force]]
            if broken:
                pairs.append([2, 3])
                cforce.append([0, 0, 0.1 * force])
            cpoint = [[0, 0, 4.8e-4], [0, 0, 9.5e-4 - disp], [0, 0, 0.0]] + ([[0, 0, 2.5e-4]] if broken else [])
            snap = Snapshot(
                step=step, time=t,
                ids=ids, original_ids=[g[1] for g in grains], parent_ids=[g[2] for g in grains],
                generation=[g[3] for g in grains], mass=[parts[g[0]].mass for g in grains],
                inertia=[parts[g[0]].inertia for g in grains], pos=[g[4] for g in grains],
                quat=[g[5] for g in grains], vel=[g[6] for g in grains], angvel=[g[7] for g in grains],
                strength=[45e6] * len(grains),
                initial_ids=[0, 1], initial_pos=[pos0[0], pos0[1]], initial_mass=[parts[0].mass, parts[1].mass],
                wall_ids=[BOTTOM, TOP], wall_pos=[[0, 0, 0], [0, 0, 9.5e-4 - disp]],
                wall_normal=[[0, 0, 1], [0, 0, -1]], wall_force=[[0, 0, -force], [0, 0, force]],
                wall_vel=[[0, 0, 0], [0, 0, -rate]], top_wall=TOP, bottom_wall=BOTTOM, top_displacement=disp,
                contact_pairs=pairs, contact_wall=[False, True, True] + ([False] if broken else []),
                contact_force=cforce, contact_point=cpoint,
            )
            if k == break_at:
                rec.record_event(step - 500, t - 0.5 * dt_out, 0, [2, 3], [parts[2].mass, parts[3].mass],
                                 60e6, 50e6, "splitting", n_couples=1)
                fed["events"].append(step - 500)
            rec.record(snap, parts)
            fed["steps"].append(step)
            fed["times"].append(t)
            fed["top_force"].append(force)
            fed.setdefault("snapshots", []).append(snap)
    fed["params"] = params
    return fed


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    fed = fake_run(out)
    return out, fed


# ---------------------------------------------------------------------------
# Snapshot
# ---------------------------------------------------------------------------

def _minimal(**kw):
    base = dict(step=0, time=0.0, ids=[0], original_ids=[0], parent_ids=[-1], generation=[0], mass=[1.0],
                inertia=[[1, 1, 1]], pos=[[0, 0, 0]], quat=[[1, 0, 0, 0]], vel=[[0, 0, 0]], angvel=[[0, 0, 0]])
    base.update(kw)
    return Snapshot(**base)


def test_snapshot_converts_and_freezes():
    s = _minimal()
    assert s.ids.dtype == np.int64 and s.pos.shape == (1, 3) and s.quat.shape == (1, 4)
    assert s.contact_pairs.shape == (0, 2) and s.wall_ids.shape == (0,)
    assert np.isnan(s.strength).all()
    with pytest.raises(ValueError):
        s.pos[0, 0] = 1.0  # read-only


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"pos": [[0, 0]]}, "pos"),
        ({"quat": [[1, 0, 0]]}, "quat"),
        ({"mass": [1.0, 2.0]}, "mass"),
        ({"ids": [0, 0], "original_ids": [0, 0], "parent_ids": [-1, -1], "generation": [0, 0], "mass": [1, 1],
          "inertia": [[1, 1, 1]] * 2, "pos": [[0, 0, 0]] * 2, "quat": [[1, 0, 0, 0]] * 2, "vel": [[0, 0, 0]] * 2,
          "angvel": [[0, 0, 0]] * 2}, "duplicates"),
        ({"contact_pairs": [[0, 1]]}, "contact_wall"),
        ({"wall_ids": [5], "wall_pos": [[0, 0, 0]], "wall_normal": [[0, 0, 2]], "wall_force": [[0, 0, 0]]},
         "unit"),
        ({"wall_ids": [5], "wall_pos": [[0, 0, 0]], "wall_normal": [[0, 0, 1]], "wall_force": [[0, 0, 0]],
          "top_wall": 6}, "top_wall"),
    ],
)
def test_snapshot_rejects_bad_input(kw, field):
    with pytest.raises(ValueError, match=field):
        _minimal(**kw)


# ---------------------------------------------------------------------------
# output directory
# ---------------------------------------------------------------------------

def test_refuses_existing_output(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=str(out)):
        Recorder(out, params={})
    # overwrite removes only the recorder's own files
    (out / "vtk").mkdir()
    (out / "vtk" / "grains_000000.vtu").write_text("old")
    (out / "timeseries.h5").write_text("old")
    with Recorder(out, params={"a": 1}, overwrite=True, vtk_every=None, shapes=False) as rec:
        rec.record(_minimal())
    assert (out / "notes.txt").read_text() == "mine"
    assert not (out / "vtk" / "grains_000000.vtu").exists()
    assert analysis.load_params(out) == {"a": 1}


def test_empty_existing_directory_is_fine(tmp_path):
    """An empty folder is written into directly (no staging), and the closed file is a valid, empty time series."""
    (tmp_path / "out").mkdir()
    rec = Recorder(tmp_path / "out", params={"a": 1})
    assert rec.out_dir == tmp_path / "out" and rec.target == tmp_path / "out"
    rec.close()
    assert rec.closed and sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["timeseries.h5"]
    assert analysis.load_params(tmp_path / "out") == {"a": 1}
    assert analysis.load_timeseries(tmp_path / "out") == {}  # no snapshot yet: no series table
    assert analysis.load_events(tmp_path / "out")["step"].size == 0


def test_bad_recorder_arguments(tmp_path):
    with pytest.raises(TypeError, match="params"):
        Recorder(tmp_path / "a", params=None)
    with pytest.raises(ValueError, match="h5_every"):
        Recorder(tmp_path / "b", params={}, h5_every=0)
    with pytest.raises(ValueError, match="domain"):
        Recorder(tmp_path / "c", params={"domain": [[0, 0, 0], [0, 1, 1]]})


# ---------------------------------------------------------------------------
# HDF5
# ---------------------------------------------------------------------------

def test_h5_layout(run_dir):
    out, fed = run_dir
    n = len(fed["steps"])
    with h5py.File(out / "timeseries.h5", "r") as f:
        assert json.loads(f.attrs["params"]) == json.loads(json.dumps(fed["params"]))
        assert f.attrs["original_ids"].tolist() == [0, 1]
        s = f["series"]
        for name in ("step", "time", "top_displacement", "top_force", "bottom_force", "grain_count",
                     "mass_fraction_min", "mass_fraction_mean", "mass_fraction_max", "mean_displacement",
                     "kinetic_energy", "mean_contact_force"):
            assert s[name].shape == (n,), name
        assert s["step"].dtype == np.int64 and s["time"].dtype == np.float64
        assert s["euler"].shape == (n, 2, 3) and s["wall_force"].shape == (n, 2, 3)
        assert s["step"].chunks is not None and s["step"].maxshape == (None,)
        np.testing.assert_array_equal(s["step"][:], fed["steps"])
        np.testing.assert_allclose(s["top_force"][:], fed["top_force"], rtol=1e-12)
        np.testing.assert_array_equal(s["grain_count"][:], [2] * 6 + [3] * 6)
        g = f["grains"]
        assert g["pos"].shape == (2 * 6 + 3 * 6, 3) and g["quat"].shape[1] == 4
        np.testing.assert_array_equal(s["grain_offset"][:], np.cumsum([0] + [2] * 6 + [3] * 5))
        e = f["events"]
        assert e["step"].shape == (1,)
        assert e["fragments"][0].tolist() == [2, 3]
        assert e["mechanism"][0].decode() == "splitting"
        assert h5py.check_string_dtype(e["mechanism"].dtype).encoding == "utf-8"
        sh = f["shapes"]
        assert sorted(sh["id"][:].tolist()) == [0, 1, 2, 3]
        assert np.all(sh["sphericity"][:] > 0.5) and np.all(sh["sphericity"][:] <= 1.0)


def test_h5_derived_columns(run_dir):
    out, fed = run_dir
    ts = analysis.load_timeseries(out)
    parts = fake_particles()
    m_total = parts[0].mass + parts[1].mass
    # mass is conserved by the fake split and the fractions are relative to the initial total
    np.testing.assert_allclose(ts["mass_total"], m_total, rtol=1e-12)
    # the paper's mass fraction (m / m_original): 1 and 1, then two halves and 1
    np.testing.assert_allclose(ts["mass_fraction_mean"][:6], 1.0, rtol=1e-12)
    np.testing.assert_allclose(ts["mass_fraction_mean"][6:], 2.0 / 3.0, rtol=1e-12)
    np.testing.assert_allclose(ts["mass_fraction_max"], 1.0, rtol=1e-12)
    # the share of the total initial mass: 1/2 each, then 1 / grain count
    np.testing.assert_allclose(ts["mass_share_mean"][:6], 0.5, rtol=1e-12)
    np.testing.assert_allclose(ts["mass_share_mean"][6:], 1.0 / 3.0, rtol=1e-12)
    # mean contact force over grain-grain contacts only
    f = np.asarray(fed["top_force"])
    np.testing.assert_allclose(ts["mean_contact_force"][:6], f[:6], rtol=1e-12)
    np.testing.assert_allclose(ts["mean_contact_force"][6:], 0.55 * f[6:], rtol=1e-12)
    assert ts["n_contacts"].tolist() == [1] * 6 + [2] * 6
    # kinetic energy: grain 1 translating down at rate/2 and spinning about z
    s = fed["snapshots"][3]
    ke = analysis.kinetic_energy(s.mass, s.inertia, s.quat, s.vel, s.angvel)
    assert ts["kinetic_energy"][3] == pytest.approx(ke.total, rel=1e-12)
    v, w, inertia = 0.5 * RATE, SPIN, parts[1].inertia[0]  # sphere: isotropic
    expect = 0.5 * parts[1].mass * v * v + 0.5 * inertia * w * w
    assert ts["kinetic_energy"][3] == pytest.approx(expect, rel=1e-3)
    # displacement of the material of each original; the split does not move grain 0's material
    np.testing.assert_allclose(ts["original_displacement"][:, 0], 0.0, atol=VOXEL * 1e-9)
    disp = 0.5 * RATE * np.asarray(fed["times"])
    np.testing.assert_allclose(ts["mean_displacement"], 0.5 * disp, rtol=1e-9, atol=1e-15)


def test_euler_angles_continuous_through_breakage(run_dir):
    out, fed = run_dir
    ts = analysis.load_timeseries(out)
    t = np.asarray(fed["times"])
    # grain 1 spins about world z: γ = ω t (wrapped), α = β = 0
    gamma = np.angle(np.exp(1j * SPIN * t))
    np.testing.assert_allclose(ts["euler"][:, 1, 2], gamma, atol=1e-9)
    np.testing.assert_allclose(ts["euler"][:, 1, :2], 0.0, atol=1e-9)
    # grain 0 never rotates; its largest piece (a half, new principal frame) must not jump
    np.testing.assert_allclose(ts["euler"][:, 0, :], 0.0, atol=1e-9)
    assert ts["largest_id"][-1, 0] in (2, 3)
    assert 0.4 < ts["largest_mass_fraction"][-1, 0] < 0.6


_KILL_SCRIPT = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {root!r})
    from idem_yade.results.output import Recorder, Snapshot
    rec = Recorder({out!r}, params={{"dt": 1e-9}}, vtk_every=None, shapes=False)
    for k in range(5):
        s = Snapshot(step=k, time=k * 1e-9, ids=[0, 1], original_ids=[0, 1], parent_ids=[-1, -1],
                     generation=[0, 0], mass=[1.0, 2.0], inertia=[[1, 1, 1]] * 2,
                     pos=[[0, 0, k * 1e-6], [0, 0, 1]], quat=[[1, 0, 0, 0]] * 2,
                     vel=[[0, 0, 1e-3], [0, 0, 0]], angvel=[[0, 0, 0]] * 2,
                     contact_pairs=[[0, 1]], contact_wall=[False], contact_force=[[0, 0, k]],
                     contact_point=[[0, 0, 0.5]])
        rec.record(s)
        if k == 1:
            rec.record_event(k, k * 1e-9, 0, [5, 6], [0.5, 0.5], 1e6, 1e6, "splitting")
        print(k, flush=True)
    # mid-run: the recorder is open, nothing is closed; block until killed
    sys.stdin.read()
    """
)


def test_h5_readable_after_kill(tmp_path):
    out = tmp_path / "killed"
    script = _KILL_SCRIPT.format(root=str(ROOT), out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        lines = 0
        while lines < 5:
            line = proc.stdout.readline()
            assert line, "the writer died before writing 5 rows"
            lines += 1
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stdin.close()
    assert proc.returncode == -signal.SIGKILL
    ts = analysis.load_timeseries(out)
    n = ts["step"].size
    assert n == 5
    assert all(v.shape[0] == n for v in ts.values())
    np.testing.assert_array_equal(ts["step"], np.arange(n))
    np.testing.assert_allclose(ts["mean_contact_force"], np.arange(n))
    ev = analysis.load_events(out)
    assert ev["mechanism"].tolist() == ["splitting"]
    with h5py.File(out / "timeseries.h5", "r") as f:  # plain h5py too
        assert f["series/step"].shape[0] == 5 and f["grains/id"].shape[0] == 10


def test_record_cadence_and_closed(tmp_path):
    with Recorder(tmp_path / "o", params={}, h5_every=10, vtk_every=None, shapes=False) as rec:
        written = [rec.record(_minimal(step=k)) for k in range(25)]
        assert rec.wants(30) and not rec.wants(29)
        assert rec.record(_minimal(step=24), force=True)  # the last step, forced
        assert not rec.record(_minimal(step=24), force=True)  # never twice
    assert written == [k in (0, 10, 20) for k in range(25)]
    assert analysis.load_timeseries(tmp_path / "o")["step"].tolist() == [0, 10, 20, 24]
    assert rec.closed
    with pytest.raises(RuntimeError, match="closed"):
        rec.record(_minimal(step=30))


def test_first_snapshot_with_fragments_needs_initial_state(tmp_path):
    with Recorder(tmp_path / "o", params={}, vtk_every=None, shapes=False) as rec:
        with pytest.raises(ValueError, match="initial_ids"):
            rec.record(_minimal(parent_ids=[3]))


# ---------------------------------------------------------------------------
# VTK
# ---------------------------------------------------------------------------

def test_vtu_read_back(run_dir):
    out, fed = run_dir
    parts = fake_particles()
    vtus = sorted((out / "vtk").glob("grains_*.vtu"))
    assert len(vtus) == len(fed["steps"])
    last = fed["snapshots"][-1]
    m = meshio.read(vtus[-1])
    n_tri = sum(parts[i].surface_mesh()[1].shape[0] for i in last.ids.tolist())
    n_pts = sum(parts[i].surface_mesh()[0].shape[0] for i in last.ids.tolist())
    blocks = {c.type: c.data for c in m.cells}
    assert blocks["triangle"].shape == (n_tri, 3) and blocks["quad"].shape == (2, 4)
    assert m.points.shape == (n_pts + 8, 3)
    for name in ("body_id", "parent_id", "generation", "original_id", "kind", "velocity", "angular_velocity"):
        assert name in m.cell_data, name
    tri_ids = m.cell_data["body_id"][0]
    assert sorted(set(tri_ids.tolist())) == [1, 2, 3]
    assert m.cell_data["body_id"][1].tolist() == [BOTTOM, TOP]
    assert set(m.cell_data["parent_id"][0][tri_ids == 2].tolist()) == {0}
    assert set(m.cell_data["generation"][0][tri_ids == 3].tolist()) == {1}
    assert m.point_data["velocity"].shape == m.points.shape
    # walls span the domain box in x and y, at the wall heights
    quad = m.points[blocks["quad"]]
    np.testing.assert_allclose(quad[0, :, 2], 0.0)
    np.testing.assert_allclose(quad[1, :, 2], 9.5e-4 - RATE * fed["times"][-1], rtol=1e-12)
    np.testing.assert_allclose(quad[:, :, :2].min(axis=1), [DOMAIN[0][:2]] * 2)
    np.testing.assert_allclose(quad[:, :, :2].max(axis=1), [DOMAIN[1][:2]] * 2)
    # the file is XML (binary, zlib-compressed data arrays), as ParaView reads it
    root = ET.parse(vtus[-1]).getroot()
    assert root.get("type") == "UnstructuredGrid" and root.get("compressor") == "vtkZLibDataCompressor"
    assert {da.get("format") for da in root.iter("DataArray")} == {"binary"}


def test_world_transform_of_a_rotated_translated_grain(tmp_path):
    parts = fake_particles()
    p = parts[3]  # a half sphere: not symmetric
    angle = 0.7
    q = np.array([math.cos(angle / 2), 0.0, math.sin(angle / 2) * 0.6, math.sin(angle / 2) * 0.8])
    pos = np.array([1e-3, -2e-3, 5e-4])
    vel, w = np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, 3.0])
    s = Snapshot(step=0, time=0.0, ids=[3], original_ids=[3], parent_ids=[-1], generation=[0], mass=[p.mass],
                 inertia=[p.inertia], pos=[pos], quat=[q], vel=[vel], angvel=[w])
    with Recorder(tmp_path / "o", params={}, shapes=False) as rec:
        rec.record(s, {3: p})
    m = meshio.read(tmp_path / "o" / "vtk" / "grains_000000.vtu")
    verts, faces = p.surface_mesh(frame="body")
    from scipy.spatial.transform import Rotation

    r = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    expect = pos + verts @ r.T
    np.testing.assert_allclose(m.points, expect, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(m.cells[0].data, faces)
    # grid frame round trip: the world surface is the grid surface moved rigidly
    grid_verts, _ = p.surface_mesh(frame="grid")
    back = (m.points - pos) @ r  # world → body
    np.testing.assert_allclose(p.body_to_grid(back), grid_verts, atol=1e-15)
    # rigid-body point velocity v + ω × (x - pos)
    np.testing.assert_allclose(m.point_data["velocity"], vel + np.cross(w, m.points - pos), atol=1e-15)


def test_pvd_is_a_valid_collection(run_dir):
    out, fed = run_dir
    root = ET.parse(out / "vtk" / "grains.pvd").getroot()
    assert root.tag == "VTKFile" and root.get("type") == "Collection"
    sets = root.find("Collection").findall("DataSet")
    assert len(sets) == len(fed["steps"])
    np.testing.assert_allclose([float(d.get("timestep")) for d in sets], fed["times"], rtol=0, atol=0)
    for d in sets:
        assert (out / "vtk" / d.get("file")).is_file()
    names = [d.get("file") for d in sets]
    assert names == sorted(names) and len(set(names)) == len(names)
