"""Every way of starting or resuming a run goes through the one assembly (issue 25, docs/design.md §2).

The CLI (``idem-yade run``, ``idem-yade resume``), the Python API (:func:`idem_yade.run`,
:func:`idem_yade.resume`, ``run_standalone``, ``run_oedometer``, ``resume_standalone``) and
the YADE scripts (``yade_scripts/*.py``, in YADE) all call
:func:`idem_yade.runner.assembly.assemble` (a new run) or
:func:`~idem_yade.runner.assembly.assemble_resume` (a resumed one), the one place where a
run's set-up, scene, host, programme, outputs and checkpoints are put together: shown by
wrapping those two functions and starting runs each way, and by reading the starters'
source for any assembly of their own.
"""

import ast
import json
import os
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

import idem_yade
from idem_yade import cli
from idem_yade.experiments import OedometerSetup, SingleSphereSetup
from idem_yade.results.checkpoint import RunInterrupted
from idem_yade.runner import assembly

ROOT = Path(__file__).resolve().parents[1]
YADE = shutil.which("yade")

#: a sphere of 12 voxels: a run of a few hundred steps takes a second
SPHERE = dict(grain_voxels=12, breakage=False, output_every=100)


class _Stop(Exception):
    """Raised by the wrapped assembly once the call is recorded: nothing is run."""


@pytest.fixture
def assembly_calls(monkeypatch):
    """The calls of ``assemble`` / ``assemble_resume``: each is recorded, then stops the run (``_Stop``)."""
    calls = []

    def assemble(setup, out_dir, hosting, **options):
        calls.append(("assemble", hosting.engine, setup.name, Path(out_dir)))
        raise _Stop

    def assemble_resume(out_dir, hosting, **options):
        calls.append(("assemble_resume", hosting.engine, Path(out_dir)))
        raise _Stop

    monkeypatch.setattr(assembly, "assemble", assemble)
    monkeypatch.setattr(assembly, "assemble_resume", assemble_resume)
    return calls


@pytest.fixture
def interrupted_run(tmp_path):
    """A standalone run stopped by Ctrl-C (SIGINT) after its checkpoint at step 200: resumable."""
    out = tmp_path / "interrupted"

    def interrupt(step, path):
        if step >= 200:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(RunInterrupted):
        assembly.run_standalone(SingleSphereSetup(**SPHERE), out, n_steps=400, progress=False, checkpoint_every=100,
                                on_checkpoint=interrupt, vtk=False)
    return out


def test_the_cli_and_the_python_api_start_runs_through_assemble(tmp_path, assembly_calls):
    setup = SingleSphereSetup(**SPHERE)
    with pytest.raises(_Stop):
        cli.main(["run", "single-sphere", "--steps", "10", "--out", str(tmp_path / "cli"), "--param", "grain_voxels",
                  "12"])
    with pytest.raises(_Stop):
        idem_yade.run(setup, tmp_path / "api", n_steps=10, progress=False)
    with pytest.raises(_Stop):
        assembly.run_standalone(setup, tmp_path / "standalone", n_steps=10, progress=False)
    with pytest.raises(_Stop):
        assembly.run_oedometer(OedometerSetup(n_grains=8), tmp_path / "oedometer", progress=False)
    assert assembly_calls == [("assemble", "standalone", "single_sphere", tmp_path / "cli"),
                              ("assemble", "standalone", "single_sphere", tmp_path / "api"),
                              ("assemble", "standalone", "single_sphere", tmp_path / "standalone"),
                              ("assemble", "standalone", "oedometer", tmp_path / "oedometer")]


def test_the_cli_and_the_python_api_resume_runs_through_assemble_resume(interrupted_run, assembly_calls):
    out = interrupted_run
    with pytest.raises(_Stop):
        cli.main(["resume", str(out)])
    with pytest.raises(_Stop):
        idem_yade.resume(out, progress=False)
    with pytest.raises(_Stop):
        assembly.resume_standalone(out, progress=False)
    assert assembly_calls == [("assemble_resume", "standalone", out)] * 3


def test_a_run_resumed_through_the_assembly_goes_on_from_its_checkpoint(interrupted_run):
    # the assembled run itself: the resumed loop starts at the checkpoint's step and runs to the end
    run = assembly.assemble_resume(interrupted_run, assembly.StandaloneHosting(), progress=False)
    assert run.host.step == 200 and run.programme is None and run.setup == SingleSphereSetup(**SPHERE)
    assert run.go() is run.sim and run.host.step == 400


def test_the_yade_route_of_the_cli_runs_the_experiments_yade_script(tmp_path, monkeypatch):
    # idem-yade run --engine yade (and idem_yade.run(engine="yade")) start the experiment's script in YADE,
    # whose run goes through assemble (test_a_yade_script_runs_and_resumes_through_the_one_assembly)
    cmds = []
    monkeypatch.setattr(assembly, "_yade_script", lambda experiment: ("yade", ROOT / "yade_scripts" / f"{experiment}.py"))
    monkeypatch.setattr(assembly, "_call_yade", lambda cmd: cmds.append(cmd) or 0)
    assert cli.main(["run", "single-sphere", "--engine", "yade", "--steps", "10", "--out", str(tmp_path / "y")]) == 0
    assert idem_yade.run(SingleSphereSetup(**SPHERE), tmp_path / "z", engine="yade", n_steps=10) == 0
    assert [Path(c[3]).name for c in cmds] == ["single_sphere.py"] * 2
    assert all(Path(c[3]).parent == ROOT / "yade_scripts" for c in cmds)


@pytest.mark.yade
@pytest.mark.skipif(YADE is None, reason="the yade executable is not installed (Debian package 'yade')")
def test_a_yade_script_runs_and_resumes_through_the_one_assembly(tmp_path):
    """``yade_scripts/single_sphere.py`` itself, in YADE: a run (stopped by SIGINT after a checkpoint) through
    ``assemble`` with the YADE host, then ``resume=1`` through ``assemble_resume``, to the run's end."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    case = ROOT / "tests" / "yade_cases" / "case_assembly.py"
    results = []
    for mode in ("start", "resume"):
        out = tmp_path / f"{mode}.json"
        proc = subprocess.run([YADE, "-n", "-x", str(case), str(out), mode, str(tmp_path / "run")], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0 and out.exists(), proc.stdout[-3000:] + proc.stderr[-3000:]
        results.append(json.loads(out.read_text()))
    start, resumed = results
    assert start["calls"] == [{"function": "assemble", "engine": "yade", "experiment": "single_sphere"}]
    assert start["code"] == 130 and 200 <= start["last_step"] < 400  # interrupted after its checkpoint
    assert resumed["calls"] == [{"function": "assemble_resume", "engine": "yade"}]
    assert resumed["code"] == 0 and resumed["last_step"] == 400


#: What only the assembly makes: a run's loop, outputs, checkpoints, loading programme and standalone host.
_ASSEMBLY_ONLY = {"Simulation", "Recorder", "Checkpointer", "OedometerRun", "StandaloneHost"}


def _constructions(path):
    """``(line, name)`` of each call in ``path`` to one of :data:`_ASSEMBLY_ONLY` (or its ``from_state``/``resume``),
    and of ``YadeSimHost`` outside the class ``YadeHosting``."""
    tree = ast.parse(path.read_text())
    allowed = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef) and node.name == "YadeHosting":
            allowed |= {id(n) for n in ast.walk(node)}
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Attribute) and f.attr in ("from_state", "resume"):
            f = f.value
        name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
        if name in _ASSEMBLY_ONLY or (name == "YadeSimHost" and id(node) not in allowed):
            found.append((node.lineno, name))
    return found


def test_no_starter_assembles_a_run_of_its_own():
    # the CLI, the API, the ensemble, the YADE driver and the scripts build none of a run's parts themselves
    starters = [ROOT / "idem_yade" / "cli.py", ROOT / "idem_yade" / "__init__.py", ROOT / "idem_yade" / "ensemble.py",
                ROOT / "idem_yade" / "runner" / "yade_script.py", *sorted((ROOT / "yade_scripts").glob("*.py"))]
    found = {p.relative_to(ROOT).as_posix(): _constructions(p) for p in starters}
    assert {k: v for k, v in found.items() if v} == {}
    # ... and the check sees them where they are made
    assert {name for _, name in _constructions(ROOT / "idem_yade" / "runner" / "assembly.py")} == _ASSEMBLY_ONLY
