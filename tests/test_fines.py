"""Comminution into fines (issue 12): a failing grain below twice the minimum fragment leaves the simulation.

The fines keep its mass, volume and momentum; grains + fines = the initial mass at every
output row, in both engines (the YADE host erases the body: ``replace`` with no
fragment, tests/yade_cases/case_fines.py).
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from idem_yade.results import analysis
from idem_yade.runner import breakage_config, run_standalone

ROOT = Path(__file__).resolve().parents[1]
CASES = ROOT / "tests" / "yade_cases"
sys.path.insert(0, str(CASES))
from _scenes import trapped_setup  # noqa: E402

YADE = shutil.which("yade")
N_STEPS = 60000  # 0.12 mm of plate travel


@pytest.fixture(scope="module")
def trapped(tmp_path_factory):
    out = tmp_path_factory.mktemp("trapped") / "run"
    setup = trapped_setup()
    sim = run_standalone(setup, out, progress=False, n_steps=N_STEPS, vtk=False)
    return setup, sim, out


def test_a_trapped_grain_below_the_minimum_is_comminuted_not_left_to_carry_kilonewtons(trapped, tmp_path):
    """A grain under twice the minimum fragment (0.7 mm as a length: 81 % of it), squeezed
    between the plates above its strength, leaves as fines: the plate force falls to zero.
    Without breakage the same grain carries more than 1 kN by 0.12 mm of plate travel."""
    setup, sim, out = trapped
    assert breakage_config(setup).min_fragment_size == 0.7e-3
    ts = analysis.load_timeseries(out)
    (ev,) = sim.events
    assert ev.mechanism == "comminution" and ev.fragments == () and ev.min_fragment_limit == "size"
    m0 = ts["mass_total"][0]
    assert ev.fines_mass == pytest.approx(m0, rel=1e-15) and sim.fines.mass == pytest.approx(m0, rel=1e-15)
    assert sim.host.particles() == {}
    after = ts["step"] > ev.step
    assert after.sum() >= 10
    assert np.all(ts["grain_count"][after] == 0) and np.all(ts["top_force"][after] == 0.0)
    # without breakage: nothing bounds the force on it but the contact springs
    off = run_standalone(dataclasses.replace(setup, breakage=False), tmp_path / "off", progress=False,
                         n_steps=N_STEPS, vtk=False)
    f_off = analysis.load_timeseries(tmp_path / "off")["top_force"]
    assert off.events == [] and f_off.max() > 1000.0
    assert ts["top_force"].max() < min(100.0, 0.05 * f_off.max())  # N


def test_the_fines_record_keeps_mass_volume_momentum_and_the_events_say_comminution(trapped):
    setup, sim, out = trapped
    ts = analysis.load_timeseries(out)
    ev = analysis.load_events(out)
    (res,) = [e.result for e in sim.events]
    m0 = ts["mass_total"][0]
    np.testing.assert_allclose(ts["mass_total"] + ts["fines_mass"], m0, rtol=1e-12, atol=0)
    assert np.abs(ts["mass_balance"]).max() <= 1e-12
    assert ts["fines_volume"][-1] == pytest.approx(m0 / setup.density, rel=1e-12)
    np.testing.assert_allclose(ts["fines_momentum"][-1], res.fines.momentum, rtol=0, atol=1e-20)
    np.testing.assert_allclose(sim.fines.momentum, res.fines.momentum, rtol=0, atol=0)
    assert sim.fines.kinetic_energy == res.fines.kinetic_energy and sim.fines.n_events == 1
    assert list(ev["mechanism"]) == ["comminution"] and ev["n_fragments"][0] == 0
    assert ev["fines_mass"][0] == pytest.approx(m0, rel=1e-15)
    assert list(ev["min_fragment_limit"]) == ["size"]
    assert ev["min_fragment_volume"][0] == pytest.approx(np.pi / 6 * 0.7e-3**3, rel=1e-12)
    # after it: the grading is all fines, B_r above 1 (finer than the ultimate grading)
    last = ts["grading_passing"][-1]
    np.testing.assert_allclose(last, 1.0, rtol=0, atol=1e-15)
    assert ts["relative_breakage"][0] == 0.0 and ts["relative_breakage"][-1] > 1.0


@pytest.mark.yade
@pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')")
def test_yade_erases_the_comminuted_grain_and_sums_the_same_work(trapped, tmp_path):
    """The same run hosted by YADE: the grain is erased from O.bodies, its mass goes to the
    fines, the mass balance holds at every row; and on a scene whose trajectory both
    hosts share (the kicked three particles), the hosts' work sums agree, and the YADE host's kinetic
    energy from its bulk states is its body views' sum."""
    from _scenes import kicked_three_particle
    from idem_yade.mechanics.integrator import WORK_TERMS, Engine

    _, sim, _ = trapped
    out_json, out_dir = tmp_path / "fines.json", tmp_path / "yade_run"
    n_work = 2000
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    proc = subprocess.run([YADE, "-n", "-x", str(CASES / "case_fines.py"), str(out_json), str(out_dir), str(N_STEPS),
                           str(n_work)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0 or not out_json.exists():
        pytest.fail(f"case_fines.py failed (exit {proc.returncode})\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    y = json.loads(out_json.read_text())
    assert y["iter"] == N_STEPS
    (ev,) = y["events"]
    assert ev["mechanism"] == "comminution" and ev["fragments"] == [] and ev["limit"] == "size"
    # the same grain fails at about the same plate travel (the trajectories part by 1e-5 in
    # the bouncing before it fails, so the check it fails at may differ by one)
    assert abs(ev["step"] - sim.events[0].step) <= 2 * round(trapped[0].interval("check") / trapped[0].dt)
    assert y["erased"] == [True] and y["host_ids"] == [] and y["model_ids"] == []
    assert y["fines_mass"] == pytest.approx(y["initial_mass"], rel=1e-15)
    ts = analysis.load_timeseries(out_dir)
    np.testing.assert_allclose(ts["mass_total"] + ts["fines_mass"], y["initial_mass"], rtol=1e-12, atol=0)
    assert np.all(ts["grain_count"][ts["step"] > ev["step"]] == 0)
    assert np.all(ts["fines_mass"][ts["step"] > ev["step"]] == y["fines_mass"])
    # the energy account closes in YADE too (the comminuted grain's energy went with the fines)
    work = ts["energy_wall_work"] + ts["energy_gravity_work"]
    # (4 µJ: the sphere starts touching the plates and fails at the step its criterion is met, issue 28)
    assert work[-1] > 2e-6 and ts["energy_fines"][-1] > 0.0
    assert np.max(np.abs(ts["energy_residual"][work > 0]) / work[work > 0]) <= 0.05
    # the work sums, step by step from the same forces, are the standalone engine's
    _, scene = kicked_three_particle()
    engine = Engine(scene)
    engine.step(n_work)
    assert y["work_iter"] == n_work
    for k, name in enumerate(WORK_TERMS):
        assert abs(y["work"][k]) > 0.0, name
        assert y["work"][k] == pytest.approx(engine.work[k], rel=1e-6), name
    # YadeSimHost.kinetic_energy (one bulk read, the settling after a breakage) is its views' sum
    assert y["kinetic_arrays"] > 0.0
    assert y["kinetic_arrays"] == pytest.approx(y["kinetic_views"], rel=1e-12)
