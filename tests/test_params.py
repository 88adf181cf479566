"""Parameter help from one source: every set-up field's comment gives its unit and meaning, and the
command's ``run EXPERIMENT --help`` and the YADE scripts' ``--help`` show every parameter with them."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from idem_yade import cli
from idem_yade.experiments.params import field_docs, format_default, parameter_table, split_doc
from idem_yade.experiments.setups import _SETUPS

ROOT = Path(__file__).resolve().parents[1]
YADE = shutil.which("yade")
#: every set-up class, once
SETUPS = sorted(set(_SETUPS.values()), key=lambda c: c.__name__)
#: the experiment names of the command (run EXPERIMENT)
EXPERIMENTS = tuple(cli._SCRIPTS)


def test_every_experiment_of_the_command_is_a_setup():
    assert {_SETUPS[e] for e in EXPERIMENTS} == set(SETUPS)
    assert len(SETUPS) == 4


@pytest.mark.parametrize("cls", SETUPS, ids=lambda c: c.__name__)
def test_every_field_has_a_unit_and_a_meaning(cls):
    docs = field_docs(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.name != "name"]
    assert list(docs) == names
    bad = [n for n, d in docs.items() if not d.unit or not d.meaning or len(d.meaning) < 8]
    assert bad == [], f"{cls.__name__}: fields without '# unit: meaning': {bad}"


def test_a_subclass_comment_replaces_its_base_and_units_are_read_as_written():
    sphere = field_docs(_SETUPS["single_sphere"])
    assert sphere["strength"].unit == "Pa" and "45 MPa" in sphere["strength"].meaning
    assert sphere["strength"].owner == "SingleSphereSetup" and sphere["kn"].owner == "_Common"
    assert field_docs(_SETUPS["oedometer"])["grain_voxels"].meaning == "across a grain of size d50"
    assert split_doc("m/s²: gravitational acceleration") == ("m/s²", "gravitational acceleration")
    assert split_doc("no unit here") == ("", "no unit here")


def test_a_new_field_documented_the_same_way_comes_along(tmp_path, monkeypatch):
    """What another engineer adds, documented ``# unit: meaning``, is in the help without another edit."""
    import importlib.util

    path = tmp_path / "probe_setup.py"  # inspect reads a class's comments from its file
    path.write_text("import dataclasses\n\n\ndef make(base):\n    @dataclasses.dataclass(frozen=True)\n"
                    "    class Probe(base):\n        plate_tilt: float = 0.0  # rad: tilt of the top plate\n"
                    "    return Probe\n")
    spec = importlib.util.spec_from_file_location("probe_setup", path)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "probe_setup", mod)
    spec.loader.exec_module(mod)
    probe = mod.make(_SETUPS["single_sphere"])
    d = field_docs(probe)["plate_tilt"]
    assert (d.unit, d.meaning, d.default) == ("rad", "tilt of the top plate", 0.0)
    assert any(line.split()[:3] == ["plate_tilt", "0", "rad"] and line.endswith("tilt of the top plate")
               for line in parameter_table(probe))


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_run_experiment_help_shows_every_parameter_with_default_unit_and_meaning(experiment, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["run", experiment, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "--param NAME VALUE" in out and "--engine" in out  # the options, then the parameters
    lines = out.splitlines()
    for name, d in field_docs(_SETUPS[experiment]).items():
        row = [k for k, line in enumerate(lines) if line.startswith(f"  {name} ")]
        assert row, f"{name} is not listed"
        first = lines[row[0]]
        assert f" {format_default(d.default)} " in first and f" {d.unit}" in first, first
        # the meaning follows, wrapped over this and the next lines
        text = " ".join(" ".join(lines[row[0]:row[0] + 6]).split())
        assert " ".join(d.meaning.split()) in text, (name, text)


def test_run_help_without_an_experiment_says_how_to_get_the_parameters(capsys):
    with pytest.raises(SystemExit):
        cli.main(["run", "--help"])
    out = capsys.readouterr().out
    assert "idem-yade run EXPERIMENT --help" in out and "plates" in out


@pytest.mark.yade
@pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')")
@pytest.mark.parametrize("script", ["single_sphere", "plates"])
def test_yade_script_help_lists_every_parameter_and_option_with_its_unit(script):
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    proc = subprocess.run([YADE, "-n", "-x", str(ROOT / "yade_scripts" / f"{script}.py"), "--help"], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.splitlines()
    for name, d in field_docs(_SETUPS[script]).items():
        row = [line for line in lines if line.startswith(f"  {name} ")]
        assert row and f" {d.unit} " in row[0] and d.meaning.split()[0] in row[0], (name, row)
    # the script options too, with their units
    for name, unit in (("max_steps", "steps"), ("checkpoint_seconds", "s"), ("out", "path"), ("plots", "—")):
        row = [line for line in lines if line.startswith(f"  {name} ")]
        assert row and row[0].split()[2] == unit, (name, row)
    assert "see idem_yade" not in proc.stdout
