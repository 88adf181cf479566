"""Intervals in simulated time and runs that end at their target (DESIGN.md §4, issue 22 item 2).

Breakage checks, time-series rows, VTK frames and checkpoints are given in seconds of
simulated time (or in steps of the nominal dt, converted once); the step that would pass a
check, a row or the end is shortened to land on it, so a change of dt changes nothing else.
"""

import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from idem_yade.results import analysis
from idem_yade.experiments.setups import SingleSphereSetup, ThreeParticleSetup
from idem_yade.hosts.standalone import StandaloneHost
from idem_yade.mechanics.timestep import LANDING_RTOL, land_on
from idem_yade.runner.assembly import run_standalone
from idem_yade.runner.loop import Simulation, breakage_config, interval_seconds

ROOT = Path(__file__).resolve().parents[1]


def test_land_on_shortens_the_step_that_would_pass_the_target():
    assert land_on(0.0, 1e-9, 5e-9) == (1e-9, False)
    dt, landed = land_on(4.5e-9, 1e-9, 5e-9)
    assert landed and dt == pytest.approx(0.5e-9, rel=1e-12)
    # a step that ends within the rounding of the summed time is taken as it is (bit for bit)
    t = sum([1e-9] * 199)
    assert land_on(t, 1e-9, 200 * 1e-9) == (1e-9, True)
    assert land_on(0.0, 1e-9, None) == (1e-9, False)


def test_an_interval_is_seconds_or_steps_of_the_nominal_step_not_both():
    assert interval_seconds("check", None, 200, 1e-9) == pytest.approx(2e-7, rel=1e-15)
    assert interval_seconds("check", 3e-7, None, 1e-9) == 3e-7
    with pytest.raises(ValueError, match="not both"):
        interval_seconds("check", 3e-7, 200, 1e-9)
    with pytest.raises(ValueError, match="check_interval must be a finite time > 0 s, got -1"):
        interval_seconds("check", -1.0, None, 1e-9)
    with pytest.raises(ValueError, match="not both"):
        ThreeParticleSetup(check_interval=2e-7, check_every=200)
    with pytest.raises(ValueError, match="output_interval must be finite and positive"):
        ThreeParticleSetup(output_interval=0.0)
    # the default is in time: a change of dt leaves it where it was
    assert ThreeParticleSetup(dt=1e-8).interval("check") == ThreeParticleSetup().interval("check") == 2e-7
    assert ThreeParticleSetup(dt=1e-8, check_every=20).interval("check") == pytest.approx(2e-7, rel=1e-15)


@pytest.mark.parametrize("dt", [1e-9, 0.7e-9])
def test_a_run_ends_at_its_target_travel_to_1e_9(tmp_path, dt):
    # 0.7 ns does not divide the travel time: the last step is shortened to land on it
    setup = ThreeParticleSetup(grain_voxels=16, target_displacement=3e-6, dt=dt, breakage=False)
    sim = run_standalone(setup, tmp_path / "run", progress=False, vtk=False)
    t_end = setup.target_displacement / setup.top_velocity
    assert abs(sim.host.time - t_end) <= 1e-9 * t_end
    assert abs(sim.top_displacement() - setup.target_displacement) <= 1e-9 * setup.target_displacement
    # no step past the end: at most one shortened step more per row landed on (every 1 µs)
    n_rows = math.floor(t_end / setup.interval("output"))
    assert math.ceil(t_end / dt - 1e-6) <= sim.host.step <= math.ceil(t_end / dt - 1e-6) + n_rows
    ts = analysis.load_timeseries(tmp_path / "run")
    assert ts["time"][-1] == pytest.approx(t_end, rel=1e-12)


def _check_times(dt, *, mode="adaptive", interval=5e-8, end=1e-6):
    setup = SingleSphereSetup(grain_voxels=16, dt=dt, dt_mode=mode)
    host = StandaloneHost(setup.build())
    # the regular checks' cadence: the criterion watch (which adds a check at the step a grain
    # crosses its strength, tests/test_first_fracture.py) is off, since the stand-in check breaks nothing
    sim = Simulation(host, 0, config=breakage_config(setup), check_interval=interval, output_interval=2.5e-7,
                     end_time=end, watch_criterion=False)
    times = []
    sim.check_breakage = lambda: times.append(host.time)
    sim.run()
    return np.array(times), host


def test_a_check_interval_is_the_same_in_time_whatever_dt():
    a, host_a = _check_times(1e-9)
    b, host_b = _check_times(0.7e-9)
    c, host_c = _check_times(0.3e-9, mode="fixed")
    expected = 5e-8 * np.arange(1, 21)
    for t, host in ((a, host_a), (b, host_b), (c, host_c)):
        np.testing.assert_allclose(t, expected, rtol=10 * LANDING_RTOL, atol=0)
        assert host.time == pytest.approx(1e-6, rel=1e-12)
    assert host_a.step < host_b.step < host_c.step  # the same times in different step counts


def _first_fracture(dt):
    setup = SingleSphereSetup(grain_voxels=20, strength=10e6, dt=dt)
    host = StandaloneHost(setup.build())
    sim = Simulation(host, 0, config=breakage_config(setup), check_interval=2e-8, output_interval=1e-6)
    while not sim.events and host.time < 60e-6:
        sim.run_for(10**9, until=host.time + 1e-6)
    assert sim.events, f"no fracture in 60 µs at dt = {dt}"
    return sim.events[0]


def test_a_short_run_at_two_caps_gives_the_same_first_fracture():
    # with the check in time (every 20 ns at both caps) the first fracture is found at the same
    # check, or the next one, whatever the step
    a, b = _first_fracture(1e-9), _first_fracture(2e-9)
    assert abs(a.time - b.time) <= 2 * 2e-8 + 1e-12
    assert a.parent == b.parent and len(a.fragments) == len(b.fragments)
    # measured: 9.66 and 9.68 µs, one check apart, σ_v 24.8 and 26.5 MPa (the stress grows ~7 % in
    # those 20 ns); a check at the crossing step itself would find both at the same stress
    assert a.sigma_v == pytest.approx(b.sigma_v, rel=0.10)


@pytest.mark.parametrize("motion", ["newton", "engine"])
def test_a_yade_run_ends_at_its_target_travel_to_1e_9(tmp_path, motion):
    # the YADE host lands its last step on the end time as the standalone engine does (both motions)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    proc = subprocess.run(
        ["yade", "-n", "-x", str(ROOT / "yade_scripts" / "three_particle.py"), "grain_voxels=16",
         "target_displacement=3e-6", "dt=0.7e-9", "breakage=0", f"motion={motion}", f"out={tmp_path / 'y'}"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    ts = analysis.load_timeseries(tmp_path / "y")
    assert abs(ts["time"][-1] - 1.5e-6) <= 1e-9 * 1.5e-6
    assert abs(ts["top_displacement"][-1] - 3e-6) <= 1e-9 * 3e-6
