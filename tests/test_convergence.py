"""The first fracture of one angular grain crushed between plates converges as the image is refined (issue 11).

The same functions as ``benchmarks/bench_convergence.py`` (table 1), at 32, 48 and 64
voxels across: the load through the grain and the plate travel beyond contact at the
first fracture within 10 % of the 64-voxel values. At the paper's 2 m/s the grain rings
between the plates, so each plate's force alone is not converged (it depends on the
phase of the ringing at the check that breaks the grain); at 0.5 m/s it is, within 10 %.
A few seconds a resolution.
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


@pytest.mark.parametrize("speed, converged", [(2.0, ("force_ratio", "beyond_ratio")),
                                              (0.5, ("force_ratio", "top_ratio", "beyond_ratio"))])
def test_first_fracture_load_and_travel_converge_from_32_voxels(bench, speed, converged):
    rows = bench.crushing_table((32, 48, 64), speed=speed)
    assert [r["reference"] for r in rows] == [64, 64, 64]
    for r in rows:
        assert r["fragments"] >= 2, f"{r['voxels']} voxels did not break within the travel"
        # the load is the mean of the two plates, and the criterion (45 MPa) is met near 30 N
        assert r["force"] == pytest.approx(0.5 * (r["top"] + r["bottom"]), rel=1e-12)
        assert 20.0 < r["force"] < 40.0
    verdict = bench.crushing_verdict(rows)
    for key in converged:
        assert verdict[key], (key, [(r["voxels"], round(r[key], 3)) for r in rows])
