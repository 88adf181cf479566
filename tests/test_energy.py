"""The energy account (issue 12): the hosts' work sums and the account of a run with breakage.

Work sums (idem_yade.mechanics.integrator): the numba kernels against their numpy
reference, and the discrete identity they are built on — over a leapfrog step with
YADE's local damping the kinetic energy changes by the work of the forces (walls,
gravity) minus the damping's dissipation, exactly.
"""

import math

import numpy as np
import pytest

from idem_yade.mechanics.integrator import WORK_TERMS, damping_work, integrate, integrate_numpy, step_work
from idem_yade.particles.frames import random_quat
from idem_yade.results.analysis import ENERGY_TERMS, EnergyAccount


def _state(rng, nb, fixed=None):
    return dict(
        pos=rng.normal(size=(nb, 3)),
        quat=random_quat(rng, nb),
        vel=rng.normal(size=(nb, 3)),
        angvel=rng.normal(size=(nb, 3)) * 10.0,
        angmom=rng.normal(size=(nb, 3)),
        inv_mass=rng.uniform(0.5, 2.0, nb),
        inertia=rng.uniform(0.5, 2.0, (nb, 3)),
        fixed=np.zeros(nb, dtype=bool) if fixed is None else np.asarray(fixed),
        force=rng.normal(size=(nb, 3)),
        torque=rng.normal(size=(nb, 3)),
    )


def test_work_sums_of_the_integrator_kernel_match_the_numpy_reference():
    rng = np.random.default_rng(3)
    a = _state(rng, 6, fixed=[False, True, False, False, True, False])
    b = {k: v.copy() for k, v in a.items()}
    wf, wv = rng.normal(size=(2, 3)), rng.normal(size=(2, 3))
    wa, wb = np.zeros(3), np.zeros(3)
    for _ in range(20):
        integrate(**a, gravity=(0.0, 0.0, -9.81), damping=0.3, dt=1e-3, wall_force=wf, wall_vel=wv, work=wa)
        integrate_numpy(**b, gravity=(0.0, 0.0, -9.81), damping=0.3, dt=1e-3, wall_force=wf, wall_vel=wv, work=wb)
    assert len(WORK_TERMS) == 3 and np.all(np.abs(wa) > 0)
    np.testing.assert_allclose(wa, wb, rtol=1e-12, atol=0)


def test_step_work_for_a_host_that_integrates_itself_is_the_kernels_sum():
    """What the YADE host adds at each step (before NewtonIntegrator) is what the standalone kernel adds."""
    rng = np.random.default_rng(5)
    st = _state(rng, 5)
    wf, wv = rng.normal(size=(2, 3)), rng.normal(size=(2, 3))
    g = np.array([0.0, 0.0, -9.81])
    w_host = np.zeros(3)
    step_work(st["force"], st["torque"], st["vel"], st["angvel"], st["inv_mass"], g, 0.4, 1e-3, wf, wv, w_host)
    w_ref = damping_work(st["force"], st["torque"], st["vel"], st["angvel"], st["inv_mass"], st["fixed"], g, 0.4,
                         1e-3, wall_force=wf, wall_vel=wv)
    w_kernel = np.zeros(3)
    integrate(**st, gravity=g, damping=0.4, dt=1e-3, wall_force=wf, wall_vel=wv, work=w_kernel)
    np.testing.assert_allclose(w_host, w_ref, rtol=1e-12)
    np.testing.assert_allclose(w_host, w_kernel, rtol=1e-12)


def test_kinetic_energy_changes_by_the_work_minus_the_damping_exactly():
    """Leapfrog, YADE's damping: ΔKE (half-step velocities) = Σ F·v̄ dt + gravity's work − damping, to rounding."""
    rng = np.random.default_rng(8)
    nb, dt, lam = 4, 1e-3, 0.35
    st = _state(rng, nb)
    st["torque"][:] = 0.0
    st["angvel"][:] = 0.0
    st["angmom"][:] = 0.0
    g = np.array([0.0, 0.0, -9.81])
    m = 1.0 / st["inv_mass"]
    work = np.zeros(3)
    w_force = 0.0
    ke0 = 0.5 * np.sum(m[:, None] * st["vel"] ** 2)
    for k in range(400):
        st["force"] = np.stack([np.sin(0.03 * k + np.arange(nb)), np.cos(0.02 * k) * np.ones(nb),
                                0.5 * np.ones(nb) - 0.1 * k / 400], axis=1) * 3.0
        v_old = st["vel"].copy()
        integrate(**st, gravity=g, damping=lam, dt=dt, work=work)
        w_force += float(np.sum(st["force"] * 0.5 * (v_old + st["vel"]))) * dt
    ke1 = 0.5 * np.sum(m[:, None] * st["vel"] ** 2)
    damping, gravity, _ = work
    assert damping > 0.01 * abs(w_force)  # the damping really works
    assert ke1 - ke0 == pytest.approx(w_force + gravity - damping, rel=1e-10, abs=1e-12)


def test_energy_account_sums_and_residual():
    acc = EnergyAccount(wall_work=10.0, gravity_work=0.5, elastic=3.0, kinetic=1.0, damping=4.0, friction=1.5,
                        fines=0.25, breakage=0.5)
    assert acc.work == 10.5 and acc.accounted == 10.25 and acc.residual == pytest.approx(0.25)
    assert set(acc.as_dict()) == set(ENERGY_TERMS)
    no_friction = EnergyAccount(**dict(acc.as_dict(), friction=math.nan))
    assert no_friction.accounted == 8.75


# ---------------------------------------------------------------------------------------
# the account of a run with breakage
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def crushed(tmp_path_factory):
    """The single sphere at 24 voxels, 60,000 steps (0.12 mm): splits, chips and comminutions; the fines
    vanish (``fines="vanish"``), so that the account's fines term is tested (the fine bodies' account:
    tests/test_fine_bodies.py)."""
    from idem_yade.experiments.setups import SingleSphereSetup
    from idem_yade.runner import run_standalone

    out = tmp_path_factory.mktemp("crushed") / "run"
    setup = SingleSphereSetup(grain_voxels=24, output_every=500, vtk_every=10**9, fines="vanish")
    sim = run_standalone(setup, out, progress=False, n_steps=60000, vtk=False)
    return sim, out


def test_the_energy_account_closes_at_every_output_step_of_a_run_with_breakage(crushed):
    """Work of the walls and gravity = elastic + kinetic + damping + friction + fines +
    released at breakage, within 5 % of the work at every output row."""
    from idem_yade.results import analysis

    sim, out = crushed
    ts = analysis.load_timeseries(out)
    mech = {e.mechanism for e in sim.events}
    assert {"splitting", "chipping", "comminution"} <= mech  # the test covers every kind of replacement
    work = ts["energy_wall_work"] + ts["energy_gravity_work"]
    assert work[-1] > 1e-4  # J
    for name in ENERGY_TERMS:
        assert np.all(np.isfinite(ts[f"energy_{name}"])), name
    for name in ("damping", "friction", "fines", "breakage"):
        assert ts[f"energy_{name}"][-1] > 0.0, name
    assert np.all(np.diff(ts["energy_damping"]) >= 0) and np.all(np.diff(ts["energy_friction"]) >= -1e-18)
    res = np.abs(ts["energy_residual"])
    assert res[work == 0.0].max(initial=0.0) <= 1e-15
    assert np.max(res[work > 0] / work[work > 0]) <= 0.05
    # the columns are the simulation's own account at the last step
    acc = sim.energy_account()
    assert acc.wall_work == pytest.approx(ts["energy_wall_work"][-1], rel=1e-12)
    assert acc.fines == pytest.approx(sim.fines.energy, rel=1e-12)


def test_the_grading_evolves_from_the_original_grain_towards_fines(crushed):
    from idem_yade.results import analysis

    sim, out = crushed
    run = analysis.load_run(out)
    ts, attrs = run.series, run.attrs
    sieves = np.asarray(attrs["grading_sieves"])
    assert attrs["grading_d_min"] == pytest.approx(sim.min_size, rel=1e-12)
    assert attrs["grading_d_max"] == pytest.approx(0.75e-3, rel=0.01)  # the sphere's volume-equivalent diameter
    p = ts["grading_passing"]
    assert p.shape == (ts["step"].size, sieves.size)
    assert np.all(np.diff(p, axis=1) >= -1e-15) and np.all(p[:, -1] == pytest.approx(1.0))
    np.testing.assert_allclose(p[0, :-1], 0.0)  # one grain at d_max: nothing passes below it
    np.testing.assert_allclose(p[:, 0], ts["fines_mass"] / (ts["mass_total"] + ts["fines_mass"]), atol=1e-12)
    br = ts["relative_breakage"]
    assert br[0] == 0.0 and br[-1] > 0.2 and np.all(np.isfinite(br))


def test_figures_of_the_grading_breakage_and_energy_account(crushed, tmp_path):
    from idem_yade.results import plots

    _, out = crushed
    for name in ("grading_curves.png", "breakage_fines.png", "energy_account.png"):
        path = plots.plot_figure(out, name, tmp_path / name)
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 30_000, name
    with pytest.raises(ValueError, match="unknown figure"):
        plots.plot_figure(out, "nothing.png")


def test_the_energy_account_closes_where_a_fragment_lands_in_an_unseen_overlap(tmp_path):
    """The same run (fines vanishing) with one BLAS thread (as in the Docker image) takes another trajectory: at
    step 38,400 a fragment's new node lands where its parent's surface overlapped a grain it
    had no spring with, by 12 µm between nodes. That node is moved out with the others (the
    grains around the parent, not only its contacts, are obstacles for keep_out); left in,
    its spring held 1e-4 J from nothing and the account opened by 8.5 % of the work."""
    import os
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from idem_yade.experiments.setups import SingleSphereSetup\n"
        "from idem_yade.runner import run_standalone\n"
        "from idem_yade.results import analysis\n"
        "setup = SingleSphereSetup(grain_voxels=24, output_every=500, vtk_every=10**9, fines='vanish')\n"
        "run_standalone(setup, sys.argv[1], progress=False, n_steps=60000, vtk=False)\n"
        "ts = analysis.load_timeseries(sys.argv[1])\n"
        "work = ts['energy_wall_work'] + ts['energy_gravity_work']\n"
        "m = work > 0\n"
        "print(np.max(np.abs(ts['energy_residual'][m]) / work[m]), ts['grain_count'][-1])\n"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=root)
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "run")], env=env, cwd=root,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    worst, grains = proc.stdout.split()[-2:]
    assert int(grains) > 3  # it broke
    assert float(worst) <= 0.05
