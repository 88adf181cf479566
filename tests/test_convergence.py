"""The first fracture of one angular grain crushed between plates converges as the image is refined (issue 11).

The same functions as ``benchmarks/bench_convergence.py`` (table 1), at 32, 48 and 64
voxels across: the grain breaks at the step its σ_T reaches σ_B (issue 28: σ_T/σ_B
within 3 % of 1 there), and the load through it at the first fracture is within 5 % of
the 64-voxel value. At the paper's 2 m/s the grain rings between the plates, so each
plate's force alone is not converged (it depends on the phase of the ringing at the
breaking step); at 0.5 m/s it is, within 10 %. The plate travel from contact (the grain
starts touching both plates) is within 25 %: at about 30 N a contact is a handful of
nodes, and its stiffness depends on where they sit (table 2), so the few µm of travel
to the first fracture do not converge as the load does. A few seconds a resolution.

Past the first fracture (table 3, issue 12) the benchmark averages runs of the grain
turned about the loading axis; the last test checks that those runs are one experiment.
"""

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_convergence.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_convergence", _PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("speed, converged", [(2.0, ()), (0.5, ("top_ratio",))])
def test_first_fracture_load_and_travel_converge_from_32_voxels(bench, speed, converged):
    rows = bench.crushing_table((32, 48, 64), speed=speed)
    assert [r["reference"] for r in rows] == [64, 64, 64]
    for r in rows:
        assert r["fragments"] >= 2, f"{r['voxels']} voxels did not break within the travel"
        # the load is the mean of the two plates, and the criterion (45 MPa) is met near 30 N
        assert r["force"] == pytest.approx(0.5 * (r["top"] + r["bottom"]), rel=1e-12)
        assert 20.0 < r["force"] < 40.0
        assert 1.0 <= r["ratio"] <= 1.03, r  # broken at the step σ_T passed σ_B
        assert abs(r["force_ratio"] - 1.0) <= 0.05, r
        assert abs(r["beyond_ratio"] - 1.0) <= 0.25, r
    verdict = bench.crushing_verdict(rows)
    for key in converged:
        assert verdict[key], (key, [(r["voxels"], round(r[key], 3)) for r in rows])


@pytest.fixture(scope="module")
def crushing():
    spec = importlib.util.spec_from_file_location("bench_crushing", _PATH.parent / "bench_crushing.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_turning_the_grain_about_the_loading_axis_is_the_same_experiment(crushing, tmp_path):
    """The crushing convergence (bench_convergence table 3) averages runs of one grain turned about the
    loading axis: that is a symmetry of the plates, so up to the first fracture the turned runs are the
    same run (the same check breaks the grain, into the same pieces: equal to a few voxels; the criterion
    stress to rounding carried through the contacts), and the orientation the grain is given is kept."""
    import numpy as np

    runs = {}
    for az in (0.0, 30.0):
        r = crushing.crush(24, 0.03e-3, tmp_path / f"az{az:g}", grain="angular", azimuth=az)
        ev = crushing.analysis.load_run(r["out"]).events
        runs[az] = r, ev
    (r0, e0), (r1, e1) = runs[0.0], runs[30.0]
    assert e0["step"].size >= 1 and e1["step"].size >= 1
    assert e0["step"][0] == e1["step"][0]
    assert e0["mechanism"][0] == e1["mechanism"][0]
    m0, m1 = np.sort(e0["masses"][0]), np.sort(e1["masses"][0])
    assert m0.size == m1.size
    np.testing.assert_allclose(m1, m0, rtol=0.0, atol=1e-3 * m0.sum())  # a few voxels of the grain's ~7,000
    assert e1["sigma_v"][0] == pytest.approx(e0["sigma_v"][0], rel=0.01)
    assert r1["first_force"] == pytest.approx(r0["first_force"], rel=0.01)
    # the turn itself: the grain's orientation is a rotation by 30° about z
    scene = crushing.turn_about_loading_axis(
        crushing.SingleSphereSetup(grain_voxels=24).build(particles=[crushing.angular_particle(24)]), 30.0)
    (body,) = scene.bodies.values()
    np.testing.assert_allclose(body.quat, [np.cos(np.radians(15.0)), 0.0, 0.0, np.sin(np.radians(15.0))], atol=1e-15)
