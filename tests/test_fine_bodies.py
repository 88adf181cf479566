"""Fines stay in the mechanics as unbreakable fine bodies (issue 21, item 3).

Material below the minimum fragment (chips, comminuted grains) becomes one sphere body
per chip (``idem_yade.breakage.fines``): its exact mass, inside its own voxels (no
overlap with its siblings), never checked for breakage, in the checkpoints and the VTK
frames, counted in the grading at its chip's true size. ``fines="vanish"`` keeps the old
behaviour (tests/test_fines.py runs it).
"""

import dataclasses
import math
import os
import shutil
import signal
import sys
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest

from idem_yade import cli
from idem_yade.breakage import BreakageConfig
from idem_yade.breakage import fines as fn
from idem_yade.breakage.fragment import fines_of_pieces
from idem_yade.experiments.setups import SingleSphereSetup
from idem_yade.particles import grains
from idem_yade.particles.frames import matrix_to_quat, quat_to_matrix
from idem_yade.particles.particle import ImageParticle
from idem_yade.results import analysis
from idem_yade.results import checkpoint as ck
from idem_yade.runner import run_standalone

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT / "tests" / "yade_cases"))
import compare_runs  # noqa: E402
from _scenes import trapped_setup  # noqa: E402

H = 0.75e-3 / 20


def _sphere():
    return ImageParticle.from_mask(grains.sphere(20), H, density=2650.0)


def _world_nodes(body):
    """(n, 3) world nodes of a placed body dict ``{particle, pos, quat}``."""
    return body["pos"] + body["particle"].nodes @ quat_to_matrix(body["quat"]).T


def _depth(body, points):
    """Signed distance (m, > 0 inside) of world ``points`` in a placed body (its smoothed field)."""
    local = (points - body["pos"]) @ quat_to_matrix(body["quat"])
    return body["particle"].distance(local)[0]


def test_chips_are_below_the_minimum_inside_their_voxels_and_keep_mass_and_momentum():
    """The top third of a 20-voxel sphere as fines, cut below a 120-voxel minimum: every chip
    at most 120 voxels; its fine body has its mass exactly, its centre in its voxels, no node
    inside a sibling (the fragment below, whose smoothed field fills the notches a little, or
    another fine body) and no sibling node inside it; the chips' mass and momentum add up to
    the voxels' to 1e-12, before and after fitting them outside the fragment."""
    parent = _sphere()
    idx = np.argwhere(parent.mask)
    zc = idx[:, 2].min() + 0.67 * (idx[:, 2].max() - idx[:, 2].min())
    top = idx[:, 2] >= zc
    pts = parent.field_origin + H * idx[top]
    rot = quat_to_matrix(np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2]))
    pos, vel, w = np.array([1e-3, -2e-3, 5e-4]), np.array([0.1, -0.2, 0.3]), np.array([200.0, -50.0, 100.0])
    part = fines_of_pieces(parent, pts, pos=pos, rot=rot, vel=vel, angvel=w, max_voxels=120)
    assert len(part.chips) >= 8
    assert all(c.n_voxels <= 120 for c in part.chips)
    assert sum(c.n_voxels for c in part.chips) == int(top.sum())
    assert sum(c.mass for c in part.chips) == pytest.approx(part.mass, rel=1e-12)
    mom = sum(c.mass * c.vel for c in part.chips)
    np.testing.assert_allclose(mom, part.momentum, rtol=1e-12, atol=1e-12 * np.abs(part.momentum).max())
    # the rest of the sphere as its sibling fragment, on the parent's grid frame, placed by its pose
    lower = np.zeros_like(parent.mask)
    lower[tuple(idx[~top].T)] = True
    frag = ImageParticle.from_mask(lower, H, density=2650.0, origin=parent.field_origin, parent=parent)
    g = rot @ parent.axes.T
    sib = dict(particle=frag, pos=pos + g @ (frag.centroid - parent.centroid), quat=matrix_to_quat(g @ frag.axes))
    bodies = fn.fine_bodies(part, parent_id=0, meta={"original": 0, "generation": 0}, siblings=[frag])
    chips = fn.fit_to_siblings(part.chips, [frag])
    assert len(bodies) == len(chips) and sum(c.mass for c in chips) == pytest.approx(part.mass, rel=1e-12)
    np.testing.assert_allclose(sum(c.mass * c.vel for c in chips), part.momentum, rtol=1e-12,
                               atol=1e-12 * np.abs(part.momentum).max())
    for b, c in zip(bodies, chips):
        assert b["particle"].mass == c.mass and fn.is_fine(b["meta"]) and b["meta"]["strength"] == math.inf
        assert b["meta"]["volume"] == c.volume and 0.0 < c.radius <= (3 * c.volume / (4 * np.pi)) ** (1 / 3)
        np.testing.assert_allclose(b["pos"], c.place, rtol=0, atol=1e-9 * H)
        if c.at_centroid:
            np.testing.assert_allclose(b["pos"], c.centroid, rtol=0, atol=1e-9 * H)
        np.testing.assert_array_equal(b["vel"], c.vel)
    assert sum(c.at_centroid for c in chips) >= len(chips) // 2
    placed = [sib] + bodies
    for a, pa in enumerate(placed):
        for b, pb in enumerate(placed):
            if a != b:
                assert _depth(pb, _world_nodes(pa)).max() <= 0.0, (a, b)


def test_a_crushed_sphere_keeps_all_its_mass_in_bodies_at_every_row_and_fines_are_never_broken(tmp_path):
    """A 16-voxel sphere crushed to 0.15 mm (σ_B = 20 MPa, minimum fragment 8 % of it): several
    breakages make fine bodies; the mass in bodies is the initial mass to 1e-12 at every output
    row (no fines record), the energy account closes without a fines term, no event breaks a
    fine body, the series counts them apart from the grains, the grading counts them at their
    chips' size, and the VTK frames and renderings flag them (``kind`` 2)."""
    setup = SingleSphereSetup(grain_voxels=16, strength=20e6, min_fragment_fraction=0.08, target_displacement=0.15e-3,
                              output_interval=2e-6, vtk_interval=2e-5, fines="bodies")
    out = tmp_path / "run"
    sim = run_standalone(setup, out, progress=False, vtk=True)
    ts = analysis.load_timeseries(out)
    m0 = sim.initial_mass
    assert np.abs(ts["mass_total"] / m0 - 1.0).max() <= 1e-12
    assert np.all(ts["fines_mass"] == 0.0) and sim.fines.mass == 0.0
    # the energy account closes without a fines term: nothing leaves (5 % of the work, as with vanishing fines)
    work = ts["energy_wall_work"] + ts["energy_gravity_work"]
    assert np.all(ts["energy_fines"] == 0.0) and work[-1] > 0.0
    assert np.max(np.abs(ts["energy_residual"][work > 0]) / work[work > 0]) <= 0.05
    made = [e for e in sim.events if e.fine_bodies]
    assert len(sim.events) >= 3 and len(made) >= 2
    fine_ids = {i for e in sim.events for i in e.fine_bodies}
    assert not fine_ids & {e.parent for e in sim.events}
    views = sim.host.bodies()
    fine = [v for v in views if fn.is_fine(v.meta)]
    assert fine and {v.id for v in fine} <= fine_ids
    assert sum(v.particle.mass for v in views) == pytest.approx(m0, rel=1e-12)
    # the series counts grains and fine bodies apart: at the last row, as the host holds them
    assert ts["fine_body_count"][-1] == len(fine) and ts["grain_count"][-1] == len(views) - len(fine)
    assert ts["fine_body_count"][0] == 0 and ts["grain_count"][0] == 1
    # the grading of the last row: every body at its true size (a fine body's chip's)
    last = -1
    sizes = np.array([fn.true_diameter(v.particle, v.meta) for v in views])
    masses = np.array([v.particle.mass for v in views])
    with h5py.File(out / "timeseries.h5", "r") as f:
        sieves = f.attrs["grading_sieves"]
    np.testing.assert_allclose(ts["grading_passing"][last], analysis.grading_curve(sizes, masses, sieves),
                               rtol=0, atol=1e-12)
    # the VTK frames flag them: kind 2
    vtus = sorted((out / "vtk").glob("grains_*.vtu"))
    m = meshio.read(vtus[-1])
    kinds, bodies = {}, None
    for k, block in enumerate(m.cells):
        if block.type == "triangle":
            bodies = m.cell_data["body_id"][k].ravel()
            for b, kd in zip(bodies, m.cell_data["kind"][k].ravel()):
                kinds[int(b)] = int(kd)
    assert {b for b, kd in kinds.items() if kd == 2} == {v.id for v in fine}
    # and the renderings read them as fine bodies (drawn in the dark shade)
    from idem_yade.results.render import scene_from_vtu

    assert {sf.body_id for sf in scene_from_vtu(vtus[-1]).surfaces if sf.fine} == {v.id for v in fine}


def test_a_comminuted_grain_stays_as_fine_bodies_that_carry_the_plates(tmp_path):
    """The trapped grain of tests/test_fines.py, with fine bodies (``fines="bodies"``): comminuted into
    bodies below the 0.7 mm minimum that stay between the plates and carry them (the plate force
    rises again), where with ``fines="vanish"`` the force falls to zero for good."""
    setup = trapped_setup(fines="bodies")
    sim = run_standalone(setup, tmp_path / "b", progress=False, n_steps=120000, vtk=False)
    ts = analysis.load_timeseries(tmp_path / "b")
    (ev,) = sim.events
    assert ev.mechanism == "comminution" and ev.fragments == () and len(ev.fine_bodies) >= 2
    assert ev.fines_mass == pytest.approx(sim.initial_mass, rel=1e-15)
    d = [fn.true_diameter(v.particle, v.meta) for v in sim.host.bodies()]
    assert max(d) <= 0.7e-3 * (1 + 1e-12)
    assert np.abs(ts["mass_total"] / sim.initial_mass - 1.0).max() <= 1e-12
    after = ts["step"] > ev.step
    assert ts["top_force"][after].max() > 100.0  # N: the bodies carry the plate


def test_resume_with_fine_bodies_is_the_uninterrupted_run(tmp_path):
    """Ctrl-C after the comminution into fine bodies, resume: every dataset is the uninterrupted run's."""
    setup = trapped_setup(fines="bodies")
    out = tmp_path / "run"

    def interrupt(step, path):
        if step >= 20000:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(ck.RunInterrupted):
        run_standalone(setup, out, n_steps=60000, progress=False, vtk=False, checkpoint_every=10000,
                       on_checkpoint=interrupt)
    state = ck.read_checkpoint(out.parent / ".run.partial" / "checkpoint.h5" if not (out / "checkpoint.h5").exists()
                               else out / "checkpoint.h5")
    metas = [b["meta"] for b in state["host"]["bodies"]]
    assert metas and all(m.get("kind") == "fine" and m.get("unbreakable") is True for m in metas)
    assert cli.main(["resume", str(out)]) == 0
    whole = tmp_path / "whole"
    run_standalone(setup, whole, n_steps=60000, progress=False, vtk=False)
    diffs, n = compare_runs.compare(whole, out)
    assert n > 10 and diffs == []


def test_fines_mode_is_checked():
    with pytest.raises(ValueError, match="fines must be one of.*'gone'"):
        BreakageConfig(fines="gone")
    with pytest.raises(ValueError, match="fines must be 'bodies'.*'gone'"):
        SingleSphereSetup(fines="gone")
    # the default is "vanish" until fine bodies are cheap (docs/performance.md)
    assert BreakageConfig().fines == "vanish" and SingleSphereSetup().fines == "vanish"
    assert dataclasses.replace(SingleSphereSetup(), fines="bodies").fines == "bodies"


@pytest.mark.yade
@pytest.mark.skipif(shutil.which("yade") is None, reason="the yade executable is not installed (Debian package 'yade')")
def test_yade_keeps_the_comminuted_grain_as_fine_bodies_with_its_mass(tmp_path):
    """The trapped grain hosted by YADE: the comminution gives YADE bodies of the chips' masses,
    flagged fine; the mass in bodies is the initial mass to 1e-12 at every row; as in the
    standalone engine (the same number of fine bodies, the same masses to 1e-12)."""
    import json
    import subprocess

    out_json, out_dir = tmp_path / "fb.json", tmp_path / "yade_run"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    proc = subprocess.run([shutil.which("yade"), "-n", "-x", str(ROOT / "tests" / "yade_cases" / "case_fine_bodies.py"),
                           str(out_json), str(out_dir), "20000"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    if proc.returncode != 0 or not out_json.exists():
        pytest.fail(f"case_fine_bodies.py failed (exit {proc.returncode})\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    y = json.loads(out_json.read_text())
    (ev,) = y["events"]
    assert ev["mechanism"] == "comminution" and ev["fragments"] == [] and len(ev["fine_bodies"]) >= 2
    ids = [str(i) for i in ev["fine_bodies"]]
    assert set(y["yade_mass"]) == set(ids) and all(y["fine"][i] for i in ids)
    for i in ids:
        assert y["yade_mass"][i] == pytest.approx(y["particle_mass"][i], rel=1e-12)
    assert sum(y["yade_mass"].values()) == pytest.approx(y["initial_mass"], rel=1e-12) and y["fines_record"] == 0.0
    ts = analysis.load_timeseries(out_dir)
    assert np.abs(ts["mass_total"] / y["initial_mass"] - 1.0).max() <= 1e-12
    sim = run_standalone(trapped_setup(fines="bodies"), tmp_path / "sa", progress=False, n_steps=20000, vtk=False)
    (sev,) = sim.events
    assert len(sev.fine_bodies) == len(ids)
    np.testing.assert_allclose(sorted(y["particle_mass"][i] for i in ids),
                               sorted(v.particle.mass for v in sim.host.bodies()), rtol=1e-12)
