"""Plots and the ``idem-yade plot`` command, on a small fake run."""

import math
import subprocess
import sys
from pathlib import Path

import pytest

from idem_yade import cli
from idem_yade.results import plots
from test_output import fake_run  # the fake simulation of the output tests (tests/ is on sys.path)

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("plots") / "run"
    fake_run(out, vtk_every=None)
    return out


def test_plot_all_writes_every_figure(run_dir):
    paths = plots.plot_all(run_dir)
    assert [p.name for p in paths] == list(plots.PLOT_NAMES)
    for p in paths:
        assert p.parent == run_dir / "plots"
        assert p.read_bytes()[:8] == PNG_MAGIC
        assert p.stat().st_size > 10_000, p.name  # not an empty canvas


def test_caption_states_the_parameters():
    text = plots.caption({"sigma_B": 45e6, "kn": 7e6, "mu": 0.4, "dt": 1e-9, "loading_rate": 0.02})
    assert text == "σ_B = 45 MPa, K = 7×10⁶ N/m, μ = 0.4, dt = 10⁻⁹ s, loading rate = 0.02 m/s"
    assert plots.caption({}) == "parameters not recorded"


def test_plot_all_refuses_a_run_without_rows(tmp_path):
    from idem_yade.results.output import Recorder

    Recorder(tmp_path / "empty", params={}).close()
    with pytest.raises(ValueError, match="no output step"):
        plots.plot_all(tmp_path / "empty")
    with pytest.raises(FileNotFoundError):
        plots.plot_all(tmp_path / "nothing")


def test_orientation_study(tmp_path):
    dirs = []
    for k, angle in enumerate((0.0, 30.0)):
        d = tmp_path / f"orient_{k}"
        fake_run(d, n_out=4, break_at=2 + k, vtk_every=None, orientation=angle)
        dirs.append(d)
    png = plots.plot_orientation_study(dirs, tmp_path / "study.png")
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000
    with pytest.raises(ValueError, match="labels"):
        plots.plot_orientation_study(dirs, tmp_path / "x.png", labels=["one"])


def test_pdf_with_standard_error_of_a_uniform_sample():
    """Fig. 23's density estimate: 1 on [0, 1) for a uniform sample, within its own standard error."""
    import numpy as np

    x = np.random.default_rng(3).uniform(0.0, 1.0, 4000)
    edges = np.linspace(0.0, 1.0, 11)
    dens, err = plots.pdf_with_standard_error(np.r_[x, np.nan], edges)
    assert np.sum(dens * np.diff(edges)) == pytest.approx(1.0, rel=1e-12)  # a density (NaN dropped)
    # binomial standard error of a bin holding p = 0.1 of n = 4000 samples, over a width of 0.1
    np.testing.assert_allclose(err, np.sqrt(dens * 0.1 * (1 - dens * 0.1) / 4000) / 0.1, rtol=1e-12)
    assert abs(err.mean() - math.sqrt(0.1 * 0.9 / 4000) / 0.1) < 0.01
    assert np.all(np.abs(dens - 1.0) < 4.0 * err)  # 4 sigma: holds for this seed and any reasonable one
    with pytest.raises(ValueError, match="increasing"):
        plots.pdf_with_standard_error(x, [0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        plots.pdf_with_standard_error([np.nan], edges)


def test_cli_plot(run_dir, capsys):
    assert cli.main(["plot", str(run_dir)]) == 0
    assert f"wrote {len(plots.PLOT_NAMES)} figures" in capsys.readouterr().out
    assert cli.main(["plot", str(run_dir / "missing")]) == 1
    assert "timeseries.h5" in capsys.readouterr().err


def test_cli_run_reports_bad_parameters(capsys, tmp_path):
    assert cli.main(["run", "three-particle", "--out", str(tmp_path / "x"), "--param", "strength", "-5"]) == 1
    assert "strength" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_python_m_idem_yade_plot(run_dir):
    res = subprocess.run([sys.executable, "-m", "idem_yade", "plot", str(run_dir)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "force_chains.png" in res.stdout
