"""Which assembly a YADE script's run goes through (tests/test_assembly.py).

    yade -n -x tests/yade_cases/case_assembly.py OUT.json start RUN_DIR
    yade -n -x tests/yade_cases/case_assembly.py OUT.json resume RUN_DIR

Wraps :func:`idem_yade.runner.assembly.assemble` and ``assemble_resume`` with a recorder
of their calls, then runs ``yade_scripts/single_sphere.py`` itself, as ``yade`` does (its
code executed in these globals): ``start`` a short run that a SIGINT after its checkpoint
at step 200 stops (exit 130, resumable), or ``resume`` it (``resume=1``). Writes the
calls, the exit code and the last step of the run's time series.
"""

import json
import os
import signal
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
from _common import ROOT  # noqa: E402 - _common puts the repository on sys.path

import idem_yade.runner.assembly as assembly  # noqa: E402

mode, run_dir = sys.argv[2], sys.argv[3]
out_json = sys.argv[1]
calls = []
_assemble, _assemble_resume = assembly.assemble, assembly.assemble_resume


def assemble(setup, out_dir, hosting, **options):
    calls.append({"function": "assemble", "engine": hosting.engine, "experiment": setup.name})
    return _assemble(setup, out_dir, hosting, **options)


def assemble_resume(out_dir, hosting, **options):
    calls.append({"function": "assemble_resume", "engine": hosting.engine})
    return _assemble_resume(out_dir, hosting, **options)


assembly.assemble, assembly.assemble_resume = assemble, assemble_resume

script = os.path.join(ROOT, "yade_scripts", "single_sphere.py")
common = [f"out={run_dir}", "shape=none", "plots=0", "progress_seconds=0"]
if mode == "start":
    argv = ["grain_voxels=12", "breakage=0", "max_steps=400", "checkpoint_every=100", "output_every=100", *common]

    # Ctrl-C once the checkpoint at step 200 is on disk: the run stops at its next stop, resumable
    def interrupt(step, path):
        if step >= 200:
            os.kill(os.getpid(), signal.SIGINT)

    import idem_yade.runner.yade_script as ys

    _run_script = ys.run_script
    ys.run_script = lambda experiment, argv=(): _run_script(experiment, argv, on_checkpoint=interrupt)
else:
    argv = ["resume=1", *common]
code = 0
sys.argv = [script, *argv]  # the script reads its arguments from sys.argv[1:]
try:
    with open(script) as fh:  # as yade runs a script: in its own globals (YADE's labels go into __builtins__)
        exec(compile(fh.read(), script, "exec"), globals())
except SystemExit as exc:
    code = exc.code if isinstance(exc.code, int) else 1

from idem_yade.results.analysis import load_timeseries  # noqa: E402

with open(out_json, "w") as fh:
    json.dump({"calls": calls, "code": code, "last_step": int(load_timeseries(run_dir)["step"][-1])}, fh)
