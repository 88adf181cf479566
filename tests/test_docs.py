"""The API reference (docs/, Sphinx + numpydoc) builds with warnings as errors.

A broken docstring (a bad numpydoc section, an undefined reference, a malformed table)
fails here, so it fails CI. numpydoc reports some faults as Python warnings rather than
Sphinx ones; those fail the build too.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_api_reference_builds_without_warnings(tmp_path):
    out = tmp_path / "html"
    cmd = [sys.executable, "-m", "sphinx", "-E", "-b", "html", "-q", "-W",
           "--keep-going", str(ROOT / "docs"), str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "WARNING" not in res.stderr and "ERROR" not in res.stderr and "Warning" not in res.stderr, res.stderr
    # a page per stage, with the stage's front-door names documented on it
    for page, name in [("particles", "ImageParticle"), ("mechanics", "ContactModel"),
                       ("breakage", "break_particle"), ("experiments", "ThreeParticleSetup"),
                       ("hosts", "StandaloneHost"), ("results", "Recorder"), ("top", "Simulation")]:
        html = (out / "api" / f"{page}.html").read_text()

        assert name in html, (page, name)
    assert "Walk-through" in (out / "walkthrough.html").read_text()
