"""Run an experiment and SIGKILL the process right after its checkpoint at or past a given step.

    /usr/bin/python3 tests/run_and_kill.py standalone KILL_AT OUT_DIR [name=value ...]
    yade -n -x tests/run_and_kill.py yade KILL_AT OUT_DIR [name=value ...]

The interrupted run the resume tests (tests/test_checkpoint.py) continue: the kill is
exact (in the checkpoint callback, so after the checkpoint is on disk) and nothing is
cleaned up, as after a power cut. ``KILL_AT`` < 0 never kills (the uninterrupted run).
With ``late=1`` the kill comes later, at the first progress report at least 700 steps
after that checkpoint, so the run has written rows the resume must cut off. With
``fail=1`` the run fails there instead (a RuntimeError, as a crash mid-run).
"""

import os
import signal
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(sys.argv[0])), ".."))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

engine, kill_at, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
args = dict(a.split("=", 1) for a in sys.argv[4:])
late = args.pop("late", "0") == "1"
fail = args.pop("fail", "0") == "1"
armed = {"step": None}


def on_checkpoint(step, path):
    if 0 <= kill_at <= step and armed["step"] is None:
        armed["step"] = step
        if fail:
            raise RuntimeError(f"a failure mid-run, after the checkpoint at step {step}")
        if not late:
            os.kill(os.getpid(), signal.SIGKILL)


def on_progress(info):
    if armed["step"] is not None and info["step"] >= armed["step"] + 700:
        os.kill(os.getpid(), signal.SIGKILL)


if engine == "standalone":
    from idem_yade.experiments.setups import setup_from_dict
    from idem_yade.runner import run_standalone

    n_steps = int(args.pop("max_steps"))
    every = int(args.pop("checkpoint_every"))
    overwrite = args.pop("overwrite", "0") == "1"
    setup = setup_from_dict(args.pop("experiment"), args)
    run_standalone(setup, out, n_steps=n_steps, checkpoint_every=every, on_checkpoint=on_checkpoint,
                   progress=on_progress, progress_seconds=0.0, overwrite=overwrite)
else:
    import idem_yade.runner.assembly as _sim
    from idem_yade.runner.yade_script import run_script

    experiment = args.pop("experiment")
    if late:  # the scripts print progress; the kill rides on the same report
        _print = _sim.print_progress

        def _progress(info, stream=None):
            _print(info, stream)
            on_progress(info)

        _sim.print_progress = _progress
    run_script(experiment, [f"{k}={v}" for k, v in args.items()] + [f"out={out}"], on_checkpoint=on_checkpoint)
