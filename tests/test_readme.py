"""The README's Python example runs as written, from a folder outside the checkout (a README that lies is a bug)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import h5py

ROOT = Path(__file__).resolve().parents[1]


def _python_block():
    text = (ROOT / "README.md").read_text()
    return re.search(r"## From Python\n\n.*?```python\n(.*?)```", text, re.S).group(1)


def test_readme_python_example_runs(tmp_path):
    # run as a user would: a script in an empty folder, the package found by its install
    # (the editable install of tools/setup.sh) or, in a bare checkout, by PYTHONPATH
    script = tmp_path / "example.py"
    script.write_text(_python_block())
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (env.get("PYTHONPATH"), str(ROOT)) if p)
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # what the example says it does: a sphere crushed (at least one breakage), its series and figures written
    m = re.search(r"(\d+) breakages, peak force ([\d.]+) N, (\d+) grains at the end", proc.stdout)
    assert m, proc.stdout
    assert int(m.group(1)) >= 1 and int(m.group(3)) >= 2 and float(m.group(2)) > 0.0
    out = tmp_path / "out" / "sphere"
    with h5py.File(out / "timeseries.h5", "r") as f:
        assert f["events/step"].shape[0] == int(m.group(1))
    assert sorted(p.name for p in (out / "plots").glob("*.png")), "the run wrote no figures"


def test_readme_figure_exists():
    for path in re.findall(r"\]\((docs/figures/[^)]+)\)", (ROOT / "README.md").read_text()):
        assert (ROOT / path).stat().st_size > 10_000
