"""YADE hosts the simulation (idem_yade.hosts.yade_host, issue 5).

Every test here runs a helper script of tests/yade_cases/ under ``yade -n -x`` (the
only way to import yade) and asserts on the JSON it writes. Without a ``yade``
executable they are skipped, saying so; CI installs YADE so they run there.
"""

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from idem_yade.results import analysis

ROOT = Path(__file__).resolve().parents[1]
CASES = ROOT / "tests" / "yade_cases"
YADE = shutil.which("yade")

pytestmark = [
    pytest.mark.yade,
    pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')"),
]


def run_yade(script, out, *args, timeout=120):
    """Run ``yade -n -x script out args`` and return the JSON it wrote to ``out``."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)  # the scripts must find the package by themselves
    proc = subprocess.run(
        [YADE, "-n", "-x", str(script), str(out), *map(str, args)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout,
    )
    if proc.returncode != 0 or not Path(out).exists():
        pytest.fail(
            f"yade {script.name} failed (exit {proc.returncode})\n--- stdout\n{proc.stdout[-4000:]}\n--- stderr\n{proc.stderr[-4000:]}"
        )
    return json.loads(Path(out).read_text())


def case(name, tmp_path, *args, timeout=120):
    return run_yade(CASES / f"case_{name}.py", tmp_path / f"{name}.json", *args, timeout=timeout)


# ---------------------------------------------------------------------------------------
# bodies, shapes, walls
# ---------------------------------------------------------------------------------------


def test_bodies_levelset_walls(tmp_path):
    r = case("bodies", tmp_path)
    h = r["voxel_size"]
    # LevelSet grid centred on the centroid (symmetric, odd number of points per axis)
    np.testing.assert_allclose(r["grid_min"], -np.array(r["grid_max"]), rtol=0, atol=1e-12 * h)
    assert all(n % 2 == 1 for n in r["grid_nGP"])
    # our nodes, unchanged; they lie on the smoothed surface, within half a voxel of
    # YADE's zero level (the voxels' surface: measured 0.45 h)
    assert r["ls_n_nodes"] == r["n_nodes"]
    assert r["ls_nodes_max_diff"] == 0.0
    assert r["ls_distance_at_nodes_max"] < 0.6 * h
    # YADE's field is minus a distance in the body frame (principal-aligned): the sign
    # of -D and its value to within the smoothing's half voxel (measured 0.47 h)
    assert r["ls_distance_at_centroid"] < -2 * h
    assert r["ls_vs_minus_D_n"] > 100
    assert r["ls_vs_minus_D_max"] < 0.6 * h
    # YADE's own mass properties of the shape are the voxels' (a 16-voxel grain)
    assert r["ls_volume_ratio"] == pytest.approx(1.0, abs=0.02)
    np.testing.assert_allclose(r["ls_inertia_ratio"], 1.0, atol=0.04)
    # mass properties and placement as given
    assert r["mass"][0] == r["mass"][1]
    np.testing.assert_array_equal(r["inertia"][0], r["inertia"][1])
    assert r["aspherical"] and r["mask"] == 0
    np.testing.assert_allclose(r["ori"][0], r["ori"][1], atol=1e-15)
    np.testing.assert_allclose(r["angmom"][0], r["angmom"][1], rtol=1e-14)
    # free tumbling: the angular momentum YADE integrates is ours and is kept
    np.testing.assert_allclose(r["angmom_after"], r["angmom"][1], rtol=1e-13)
    assert np.linalg.norm(r["angvel_after"]) > 500.0  # not reset to zero after the first step
    assert r["ke_ratio"] == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(r["pos_after"][0], r["pos_after"][1], rtol=1e-12)
    # mask = 0: overlapping grains and walls, a collider running, no interaction
    assert r["n_interactions"] == 0 and r["has_bounds"]
    # walls: fixed stays, moving moves at its constant velocity
    assert r["wall_fixed_pos"] == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(r["wall_moving_pos"][0], r["wall_moving_pos"][1], rtol=1e-12)
    assert "axis-aligned" in r["tilted_wall_error"]


# ---------------------------------------------------------------------------------------
# LS-DEM style check against YADE's analytic sphere-wall contact
# ---------------------------------------------------------------------------------------


def test_sphere_against_yade_sphere_wall(tmp_path):
    """Our 24-voxel sphere vs ``Sphere`` + ``Ig2_Wall_Sphere_ScGeom`` at the same place.

    Six wall orientations × two grain orientations × depths of 1/4, 1/2, 1, 2 voxels.
    Tolerances, in voxels h: penetration within h/4 (the node surface sits on the voxel
    surface to ±0.2 h and nodes are 2 h apart, so the deepest node misses the lowest
    point by a few hundredths of h); normal to 1e-9 rad (both are the wall's); the
    force-weighted contact point within 1 h of YADE's (on the plane) across the normal,
    and between the plane and the deepest node along it.
    """
    r = case("lsdem", tmp_path)
    h = r["voxel_size"]
    assert len(r["rows"]) == 48
    for row in r["rows"]:
        where = f"axis {row['axis']} sense {row['sense']} orientation {row['orientation']} depth {row['depth'] / h:.2f} h"
        assert row["yade_depth"] == pytest.approx(row["depth"], rel=1e-9), where
        assert row["our_depth"] is not None and row["other_contacts"] == 0, where
        assert abs(row["our_depth"] - row["yade_depth"]) <= 0.25 * h, where
        n_y, n_o = np.array(row["yade_normal"]), np.array(row["our_normal"])
        assert math.acos(min(1.0, float(n_y @ n_o))) < 1e-9, where
        d = np.array(row["our_point"]) - np.array(row["yade_point"])
        assert np.linalg.norm(d - (d @ n_y) * n_y) <= 1.0 * h, where
        assert -row["our_depth"] - 1e-12 <= d @ n_y <= 0.0, where


# ---------------------------------------------------------------------------------------
# replacing a body mid-run
# ---------------------------------------------------------------------------------------


def test_replace_body_mid_run(tmp_path):
    """Hand-made splits at iteration 300 (inside ``O.run``) and 600 (inside ``host.run``)."""
    r = case("replace", tmp_path)
    first, second = r["events"]
    assert first["iter"] == 300 and second["iter"] == 600
    for ev in (first, second):
        where = f"split at iteration {ev['iter']}"
        assert ev["parent_is_none"], where  # O.bodies[erased] is None
        assert ev["parent"] not in ev["ids"] and set(ev["new"]) <= set(ev["ids"]), where
        assert min(ev["new"]) > max(ev["old_ids"]), where  # ids are never reused
        # the host's row order, the contact model's and the particles all agree
        assert ev["ids"] == ev["model_ids"] == ev["particle_ids"], where
        assert ev["cached_states_ok"], where
        assert all(m["parent"] == ev["parent"] for m in ev["meta"].values()), where
        # the fragments are the parent, placed where it was (before the cut is opened)
        assert ev["n_voxels"][0] == ev["n_voxels"][1], where
        assert ev["voxels_match"] < 1e-9 * r["voxel_size"], where
        assert ev["mass_after"] == pytest.approx(ev["mass_before"], rel=1e-12), where
        np.testing.assert_allclose(ev["momentum_after"], ev["momentum_before"], rtol=1e-12,
                                   atol=1e-12 * np.abs(ev["momentum_before"]).max())
    assert second["parent"] in first["new"]
    assert r["iter_after_orun"] == 450 and r["iter"] == 2000 and r["finite"]
    # the new bodies get their contact forces: what YADE applies is what the model computed
    assert r["ids"] == r["result_ids"] and len(r["ids"]) == 3
    np.testing.assert_array_equal(r["forces"], r["model_force"])
    np.testing.assert_array_equal(r["torques"], r["model_torque"])
    np.testing.assert_array_equal(r["wall_force"], r["model_wall_force"])
    assert all(f[2] < 0.0 for f in r["forces"])  # each fragment is pressed by the top wall
    total = np.sum(r["forces"], axis=0) + np.sum(r["wall_force"], axis=0)
    assert np.abs(total).max() <= 1e-12 * np.abs(r["forces"]).max()  # action = reaction
    # the states read in one call (pos, quat (w, x, y, z), vel, angvel) are YADE's, bit for bit
    for bulk in r["bulk_states"]:
        np.testing.assert_array_equal(bulk, r["per_body_states"])
    # setting a wall's velocity keeps the work done since the last replacement (it used to fall
    # back to the value at that replacement); the moving top wall has done work on the grains
    assert r["work_after"] == r["work_before"] and r["work_before"][1] > 0.0


# ---------------------------------------------------------------------------------------
# YADE-hosted vs standalone: the same scene gives the same trajectories
# ---------------------------------------------------------------------------------------


def _standalone_run(n_steps, n_force, every):
    sys.path.insert(0, str(CASES))
    try:
        from _scenes import kicked_three_particle
    finally:
        sys.path.remove(str(CASES))
    from idem_yade.mechanics.integrator import Engine

    setup, scene = kicked_three_particle()
    engine = Engine(scene)
    rows = [list(engine.ids).index(s) for s in sorted(scene.bodies)]
    wrows = [list(engine.wall_ids).index(s) for s in sorted(scene.walls)]
    out = dict(forces=[], torques=[], wall_forces=[], pos=[engine.pos[rows].copy()], quat=[engine.quat[rows].copy()],
               vel=[engine.vel[rows].copy()], diameter=setup.diameter)
    for k in range(n_steps):
        engine.step(1)
        if k < n_force:
            c = engine.last_contacts
            out["forces"].append(c.force[rows].copy())
            out["torques"].append(c.torque[rows].copy())
            out["wall_forces"].append(engine.wall_force[wrows].copy())
        if (k + 1) % every == 0:
            for name in ("pos", "quat", "vel"):
                out[name].append(getattr(engine, name)[rows].copy())
    return {k: (np.array(v) if isinstance(v, list) else v) for k, v in out.items()}


def _rel(a, b):
    """Per step: max |a - b| over bodies and components / max |b| (0 where b is all zero)."""
    scale = np.abs(b).max(axis=(1, 2))
    diff = np.abs(a - b).max(axis=(1, 2))
    return np.where(scale > 0, diff / np.where(scale > 0, scale, 1.0), diff)


def test_yade_matches_standalone(tmp_path):
    """Kicked three-particle scene (16-voxel grains, dt 5 ns), 3,000 steps in both engines.

    The grains hit each other, the bottom wall and the moving top wall from the first
    few hundred steps on. Forces, torques and wall forces agree to 1e-6 relative at each
    of the first 1,000 steps; positions to 1e-6 of the grain diameter every 100 steps.
    YADE's two ways of running our step (``host.run`` and ``O.run`` with the PyRunner)
    give the same trajectory bit for bit.
    """
    n_steps, n_force, every = 3000, 1000, 100
    y = case("equivalence", tmp_path, n_steps, n_force, every)
    s = _standalone_run(n_steps, n_force, every)
    fy, ty, wy = (np.array(y[k]) for k in ("forces", "torques", "wall_forces"))
    assert fy.shape == s["forces"].shape == (n_force, 3, 3)
    # a real test: contacts on many steps, grain-grain and with walls
    assert np.count_nonzero(np.abs(fy).max(axis=(1, 2))) > 200
    assert np.count_nonzero(np.abs(wy).max(axis=(1, 2))) > 200
    assert _rel(s["forces"], fy).max() < 1e-6
    assert _rel(s["torques"], ty).max() < 1e-6
    assert _rel(s["wall_forces"], wy).max() < 1e-6
    pos_y = np.array([st["pos"] for st in y["states"]])
    assert [st["iter"] for st in y["states"]] == list(range(0, n_steps + 1, every))
    assert pos_y.shape == s["pos"].shape
    assert np.abs(s["pos"] - pos_y).max() < 1e-6 * s["diameter"]
    moved = np.abs(pos_y[-1] - pos_y[0]).max()
    assert moved > 0.01 * s["diameter"]  # the comparison is not between two resting states
    np.testing.assert_allclose(np.array([st["quat"] for st in y["states"]]), s["quat"], rtol=0, atol=1e-6)
    # PyRunner in O.engines vs host.run: identical
    assert [st["iter"] for st in y["states_orun"]] == [st["iter"] for st in y["states"]]
    for name in ("pos", "quat", "vel", "angvel"):
        np.testing.assert_array_equal([st[name] for st in y["states_orun"]], [st[name] for st in y["states"]])


def _same_states(a, b):
    """Two lists of state snapshots equal bit for bit (iterations, positions, orientations, velocities)."""
    assert [st["iter"] for st in a] == [st["iter"] for st in b]
    for name in ("pos", "quat", "vel", "angvel"):
        np.testing.assert_array_equal([st[name] for st in a], [st[name] for st in b], err_msg=name)


def test_engine_motion_is_the_standalone_engine_bit_for_bit(tmp_path):
    """``motion="engine"``: our integrator moves the grains inside the YADE host (kicked scene, 3,000 steps).

    The trajectory is the standalone engine's, bit for bit, however the host is run:
    ``host.run`` in chunks (the kernel on its own thread while the states go to YADE, bulk
    paths), ``O.run()`` through our PyRunner, ``host.run(1)`` step by step (per-body
    paths), and with the states written to YADE only every 7 steps. After each chunk
    YADE's bodies hold the host's states, angular momenta and wall forces exactly;
    ``NewtonIntegrator`` is not in ``O.engines``; a velocity set from the script between
    runs is taken up; bad options are refused with errors naming them.
    """
    n_steps, every = 3000, 100
    y = case("motion", tmp_path, n_steps, every, timeout=300)
    assert y["engines"] == ["ForceResetter", "PyRunner"]
    a = y["states"]
    assert [st["iter"] for st in a] == list(range(0, n_steps + 1, every))
    for other in ("states_orun", "states_single", "states_mirror7", "states_standalone"):
        _same_states(y[other], a)
    moved = np.abs(np.array(a[-1]["pos"]) - np.array(a[0]["pos"])).max()
    assert moved > 1e-5  # (10 µm: the grains did move and collide, not rest)
    for key in ("yade", "yade_mirror7"):
        snaps = y[key]
        _same_states(snaps, a[1:])
        for st in snaps:
            assert st["angmom"] == st["host_angmom"]
            assert st["wall_forces"] == st["host_wall_forces"]
        assert any(np.abs(st["wall_forces"]).max() > 0.0 for st in snaps)  # walls in contact in some chunks
        # O.time follows the steps integrated (dt 5 ns, fixed by the scene's upper bound here or smaller)
        times = [st["time"] for st in snaps]
        assert all(t1 > t0 for t0, t1 in zip(times, times[1:]))
        assert times[-1] <= n_steps * 5e-9 * (1 + 1e-12)
    # a velocity set from the script between runs: one step later it is that velocity (+ one step's change:
    # the grains start touching (issue 28), and the top grain is in contact, so that change is its contacts'
    # few cm/s, against the 3 m/s kick it replaced)
    vx, vy, vz = y["kicked_vel_after"]
    assert vz == pytest.approx(1.5, abs=0.1) and abs(vx) < 0.1 and abs(vy) < 0.1
    e = y["errors"]
    assert "motion" in e["motion"] and "verlet" in e["motion"]
    assert "mirror_every" in e["mirror_every"] and "0" in e["mirror_every"]
    assert "motion='engine'" in e["mirror_newton"]
    assert "collider" in e["collider"] and "NewtonIntegrator" in e["collider"]


def test_engine_motion_breakage_run_is_the_standalone_run(tmp_path):
    """Algorithm 1 with ``motion="engine"`` (three-particle scene, σ_B = 20 MPa, 6,500 steps, a grain splits at
    the step its criterion is met, stopping both hosts there): the same events and the same final states, bit
    for bit, as the standalone host in the same process; YADE's bodies hold them at the end (angular momenta
    included)."""
    y = case("motion_breakage", tmp_path, 6500, timeout=300)
    e, s = y["engine"], y["standalone"]
    assert e["events"] and e["events"] == s["events"]
    assert e["ids"] == s["ids"] and e["step"] == s["step"] == 6500
    for name in ("pos", "quat", "vel", "angvel"):
        assert e[name] == s[name], name
    assert e["kinetic_energy"] == s["kinetic_energy"]
    assert y["yade_pos"] == e["pos"]
    assert all(np.isfinite(y["yade_angmom"]).ravel())


def test_yade_host_breaks_at_the_crossing_step_both_motions(tmp_path):
    """The criterion watch (issue 28) in YADE, checks every 1,000 steps: a 12-voxel sphere breaks at the step
    its σ_T reaches σ_B (within 3 %), with ``motion="newton"`` and ``"engine"``; the engine motion at the
    standalone host's step and load exactly, YADE's integrator within a step and 1 % of the load."""
    y = case("watch", tmp_path, timeout=300)
    s = y["standalone"]
    for motion in ("newton", "engine"):
        r = y[motion]
        assert 1.0 <= r["sigma_T"] / r["strength"] <= 1.03, (motion, r)  # its own σ_B at its size
        assert r["step"] % 1000 != 0, (motion, r)  # not at a regular check
    assert y["engine"] == s
    assert abs(y["newton"]["step"] - s["step"]) <= 1
    assert y["newton"]["load"] == pytest.approx(s["load"], rel=0.01)


# ---------------------------------------------------------------------------------------
# the scripts
# ---------------------------------------------------------------------------------------


def run_script(name, tmp_path, *args, env_extra=None, timeout=120):
    """Run ``yade -n -x yade_scripts/<name>.py args summary=...`` from tmp_path; return (stdout, summary)."""
    summary = tmp_path / f"{name}.json"
    env = dict(os.environ, OMP_NUM_THREADS="1", **(env_extra or {}))
    env.pop("PYTHONPATH", None)  # the scripts find the package from their own location
    proc = subprocess.run(
        [YADE, "-n", "-x", str(ROOT / "yade_scripts" / f"{name}.py"), *map(str, args), f"summary={summary}"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout,
    )
    if proc.returncode != 0 or not summary.exists():
        pytest.fail(f"{name}.py failed (exit {proc.returncode})\n--- stdout\n{proc.stdout[-4000:]}\n--- stderr\n{proc.stderr[-4000:]}")
    return proc.stdout, json.loads(summary.read_text())


def _check_run(out, s, n_steps):
    rows = s["rows"]
    assert rows[-1]["step"] == n_steps == s["n_steps"]
    assert all(r["finite"] for r in rows)
    p = s["params"]
    h = p["diameter"] / p["grain_voxels"]
    # progress lines and the end line
    lines = [ln for ln in out.splitlines() if ln.startswith("step ")]
    assert lines and all("top wall" in ln and "steps/s" in ln for ln in lines)
    assert f"done: {n_steps:,} steps" in out
    # the top wall travels at its constant speed
    assert rows[-1]["top_displacement"] == pytest.approx(n_steps * p["dt"] * p["top_velocity"], rel=1e-9)
    # nothing explodes: the kinetic energy stays below the work the top wall has done
    for r in rows:
        assert r["kinetic_energy"] <= r["top_work"] * (1 + 1e-6) + 1e-12, r["step"]
    return rows, h


def test_three_particle_script(tmp_path):
    """A short three_particle.py run: 12-voxel grains, 8,000 steps of 2.5 ns, the top wall 40 µm down (seated,
    the unbreakable stack carries the load from the first row: 120 µm, as before the seating, would press its
    nodes half a voxel into the plates)."""
    n = 8000
    out, s = run_script("three_particle", tmp_path, "grain_voxels=12", f"max_steps={n}", "dt=2.5e-9", "breakage=0",
                        "summary_every=1000", "progress_seconds=0.2")
    rows, h = _check_run(out, s, n)
    assert all(r["grains"] == 3 for r in rows)
    # the top wall starts on the stack (issue 28): no force at the start, load from the first row on
    force = np.array([r["top_force"] for r in rows])
    assert force[0] == 0.0 and force[1] > 2.0
    # grains stay in the box: centroids inside, no node deeper than a quarter voxel behind a wall
    assert max(r["max_wall_penetration"] for r in rows) < 0.25 * h
    lx, ly, _ = s["box"]
    for r in rows:
        c = np.array(r["centroid"])
        top_z = np.array(r["wall_pos"])[1, 2]
        assert np.all(c[:, 0] > 0) and np.all(c[:, 0] < lx) and np.all(c[:, 1] > 0) and np.all(c[:, 1] < ly)
        assert np.all(c[:, 2] > 0) and np.all(c[:, 2] < top_z)


def test_single_sphere_script(tmp_path):
    """A short single_sphere.py run: the force rises steadily as the plate comes down."""
    n = 16000
    out, s = run_script("single_sphere", tmp_path, "grain_voxels=12", f"max_steps={n}", "dt=2.5e-9", "breakage=0",
                        "summary_every=2000", "shape=none")
    rows, h = _check_run(out, s, n)
    force = np.array([r["top_force"] for r in rows])
    loaded = force[force > 0]
    assert loaded.size >= 4 and np.all(np.diff(loaded) > 0)
    for r in rows:  # between the plates
        assert np.array(r["wall_pos"])[0, 2] < r["centroid"][0][2] < np.array(r["wall_pos"])[1, 2]
    bottom = np.array([r["bottom_force"] for r in rows])
    assert bottom[-1] == pytest.approx(force[-1], rel=0.05)  # quasi-static: what comes in goes out


def test_script_params_from_batch_table(tmp_path):
    """Parameters from a yade-batch table line (utils.readParamsFromTable), overridden by arguments."""
    table = tmp_path / "runs.table"
    table.write_text("description grain_voxels max_steps dt breakage top_velocity\n"
                     "first 12 300 5e-9 False 3.0\n"
                     "second 12 400 5e-9 False 4.0\n")
    out, s = run_script("single_sphere", tmp_path, "--max-steps", "200", "--shape=none",
                        env_extra={"YADE_BATCH": f"{table}:3"})
    assert s["n_steps"] == 200  # the command line beats the table
    assert s["params"]["top_velocity"] == 4.0 and s["params"]["grain_voxels"] == 12  # line 3 of the table
    assert s["params"]["dt"] == 5e-9 and s["params"]["breakage"] is False


_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def _plain(text):
    """Terminal output without its colour and cursor codes (YADE colours "<ERROR>" even in a pipe)."""
    return _ANSI.sub("", text)


def test_levelset_shapes_are_principal_for_yade(tmp_path):
    """YADE's own check of our LevelSets (LevelSet::init): volume, centre, inertia and frame.

    Our replica of YADE's computation agrees with YADE to rounding; every grain and
    fragment has a principal frame by YADE's measure (non-diagonality below its 0.005)
    and the voxels' volume. With the smoothed field, as before, most fragments did not
    (the demo's three: 0.0316, 0.0040, 0.0205, the numbers YADE printed; 0.0057, 0.0064,
    0.0077 for the demo's fragments before issue 10 changed the fracture cost).
    """
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    out = tmp_path / "levelset.json"
    proc = subprocess.run([YADE, "-n", "-x", str(CASES / "case_levelset.py"), str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0 and out.exists(), proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "<ERROR>" not in _plain(proc.stdout + proc.stderr)
    r = json.loads(out.read_text())
    limit = r["limit"]
    assert limit == 5e-3 and len(r["pieces"]) == 10
    for p in r["pieces"]:
        assert p["replica_volume"] == pytest.approx(p["yade_volume"], rel=1e-9), p["name"]
        np.testing.assert_allclose(p["replica_inertia"], p["yade_inertia"], rtol=1e-9)
        np.testing.assert_allclose(p["replica_center"], p["yade_center"], rtol=0, atol=1e-9 * p["spacing"])
        assert p["nondiagonality"] < 0.6 * limit, p["name"]
        assert p["yade_volume"] == pytest.approx(p["volume"], rel=0.03), p["name"]
    smoothed = [p["smoothed_nondiagonality"] for p in r["pieces"] if "demo fragment" in p["name"]]
    # (to 10 %: the demo's fracture surface moves by a few voxels with the CPU's rounding in the
    # compiled kernels; 0.0327, 0.0040, 0.0209 on an AMD EPYC with the same packages)
    np.testing.assert_allclose(smoothed, [0.03163, 0.00403, 0.02047], rtol=0.1)
    assert sum(p["smoothed_nondiagonality"] > limit for p in r["pieces"]) >= 5


def test_no_yade_error_in_a_run_with_breakages(tmp_path):
    """three_particle.py headless with breakages (16-voxel grains, σ_B = 20 MPa): no "<ERROR>" from YADE."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    env.pop("DISPLAY", None)
    proc = subprocess.run(
        [YADE, "-n", "-x", str(ROOT / "yade_scripts" / "three_particle.py"), "grain_voxels=16", "strength=20e6",
         "top_velocity=5", "max_steps=24000", "check_every=100", "output_every=500", "vtk_every=100000",
         f"out={tmp_path / 'y'}"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    text = _plain(proc.stdout + proc.stderr)
    assert proc.returncode == 0, text[-4000:]
    events = analysis.load_events(tmp_path / "y")
    assert events["step"].size >= 2  # fragments were made, and their LevelSets built and checked
    assert "<ERROR>" not in text, [ln for ln in text.splitlines() if "<ERROR>" in ln][:5]


def _hue_pixels(img, rgb, *, tol=0.04):
    """Number of pixels of an RGB image (uint8) of the hue of ``rgb``, saturated and lit."""
    from matplotlib.colors import rgb_to_hsv

    hsv = rgb_to_hsv(img[:, :, :3] / 255.0)
    target = rgb_to_hsv(np.array(rgb, dtype=float))[0]
    dh = np.abs(hsv[:, :, 0] - target)
    dh = np.minimum(dh, 1.0 - dh)
    return int(np.count_nonzero((dh < tol) & (hsv[:, :, 1] > 0.35) & (hsv[:, :, 2] > 0.25)))


def test_script_with_gui(tmp_path):
    """``yade three_particle.py`` with the GUI, on a virtual display (Xvfb): a side view of the grains.

    YADE's prompt gets a pseudo-terminal (``script``), so its Qt event loop runs and the
    3D view draws; the run goes on in a thread and saves the view (``snapshot=``) at the
    end. The screenshot must show the three original grains in their colours (the
    palette of the renderings); the prompt is quit once the run has written its summary.
    """
    from idem_yade.results.palette import grain_colour

    xvfb = shutil.which("xvfb-run")
    assert xvfb is not None, "xvfb-run is missing: install the Debian package xvfb (debian-packages.txt lists it)"
    summary, shot = tmp_path / "gui.json", tmp_path / "view.png"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    feeder = f"while [ ! -s {summary} ]; do sleep 0.5; done; sleep 1; echo exit"
    yade_cmd = (f"{xvfb} -a -s '-screen 0 1280x1024x24' {YADE} {ROOT / 'yade_scripts' / 'three_particle.py'} "
                f"grain_voxels=16 strength=20e6 top_velocity=5 max_steps=24000 check_every=100 output_every=500 "
                f"out= snapshot={shot} summary={summary}")
    cmd = f"({feeder}) | script -q -e -c \"{yade_cmd}\" /dev/null"
    proc = subprocess.run(["bash", "-c", cmd], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    text = _plain(proc.stdout + proc.stderr)
    assert summary.exists(), f"no summary\n{text[-4000:]}"
    s = json.loads(summary.read_text())
    assert s["rows"][-1]["step"] == 24000 and s["events"] >= 1
    assert "done: 24,000 steps" in text
    assert "could not open YADE's 3D view" not in text and "<ERROR>" not in text
    assert shot.exists(), text[-3000:]
    from matplotlib.image import imread

    img = np.rint(255.0 * imread(shot)[:, :, :3]).astype(int)
    # the grains fill a good part of the side view, each original in its own colour
    counts = [_hue_pixels(img, grain_colour(o)) for o in range(3)]
    assert all(c > 2000 for c in counts), counts


# ---------------------------------------------------------------------------------------
# the time step and wall friction (issue 11)
# ---------------------------------------------------------------------------------------


def _standalone_chip(n_steps):
    sys.path.insert(0, str(CASES))
    try:
        from _scenes import squeezed_chip
    finally:
        sys.path.remove(str(CASES))
    from idem_yade.mechanics.integrator import Engine

    engine = Engine(squeezed_chip())
    rows = []
    for _ in range(n_steps):
        engine.step()
        rows.append(dict(dt=engine.dt, time=engine.scene.time, pos=engine.pos[0].copy(), vel=engine.vel[0].copy()))
    return rows


def _standalone_walls(n_wall, mu_wall):
    sys.path.insert(0, str(CASES))
    try:
        from _scenes import kicked_three_particle
    finally:
        sys.path.remove(str(CASES))
    from idem_yade.mechanics.integrator import Engine

    _, scene = kicked_three_particle(walls_mu=mu_wall)
    engine = Engine(scene)
    wrows = [list(engine.wall_ids).index(s) for s in sorted(scene.walls)]
    out = []
    for _ in range(n_wall):
        engine.step()
        out.append(engine.wall_force[wrows].copy())
    return engine.params.wall_friction, np.array(out)


def test_yade_time_step_and_walls_mu_as_standalone(tmp_path):
    """In YADE as in the standalone engine:

    - a fixed dt above the stable one is refused before the first step, both numbers in
      the message (it used to run and blow up to "non-finite state");
    - the adaptive step: O.dt follows the chip's contacts (down from 50 ns to a few ns),
      the same steps and trajectory as the standalone engine (1e-6), and O.time is their sum;
    - walls_mu: YADE's wall forces are the standalone engine's (1e-6), and μ_wall = 0 and 1
      give different ones.
    """
    n_steps, n_wall = 1500, 900  # (the first grain-wall contact is at step 493)
    y = case("timestep", tmp_path, n_steps, n_wall, timeout=300)
    msg = y["refused"]
    assert msg is not None and "above the stable time step" in msg and y["iter_after_refusal"] == 0
    numbers = [float(s) for s in re.findall(r"([\d.]+e[-+]\d+) s", msg)]
    assert numbers[0] == pytest.approx(1e-6) and numbers[1] < 1e-6
    chip_y = y["chip"]
    chip_s = _standalone_chip(n_steps)
    dt_y = np.array([r["dt"] for r in chip_y])
    dt_s = np.array([r["dt"] for r in chip_s])
    assert dt_y[0] == 5e-8 and dt_y.min() < 0.2 * 5e-8  # it came down
    np.testing.assert_allclose(dt_y, dt_s, rtol=1e-6)
    assert chip_y[-1]["time"] == pytest.approx(dt_y.sum(), rel=1e-9)
    pos_y = np.array([r["pos"] for r in chip_y])
    pos_s = np.array([r["pos"] for r in chip_s])
    assert np.abs(pos_y - pos_s).max() < 1e-6 * 0.125e-3
    assert all(np.isfinite(r["elastic"]) for r in chip_y)
    forces = {}
    for mu_wall in (0.0, 1.0):
        w = y["walls"][str(mu_wall)]
        assert w["wall_friction"] == mu_wall
        friction_s, f_s = _standalone_walls(n_wall, mu_wall)
        assert friction_s == mu_wall
        f_y = np.array(w["forces"])
        assert _rel(f_s, f_y).max() < 1e-6
        forces[mu_wall] = f_y
    # friction on the walls changes the walls' tangential forces
    tangential = np.abs(forces[1.0][:, :, :2] - forces[0.0][:, :, :2]).max()
    assert tangential > 1e-3 * np.abs(forces[1.0]).max()


def test_yade_script_refuses_a_fixed_dt_above_the_stable_one(tmp_path):
    """single_sphere.py with dt=1e-6 dt_mode=fixed stops before the first step, saying why."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    proc = subprocess.run(
        [YADE, "-n", "-x", str(ROOT / "yade_scripts" / "single_sphere.py"), "grain_voxels=12", "dt=1e-6",
         "dt_mode=fixed", "out="], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    text = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert "above the stable time step" in text and "1e-06 s" in text
    assert "non-finite" not in text and not any(ln.startswith("step ") for ln in proc.stdout.splitlines())
