"""The assembly of a run: set-up → scene → host → programme → outputs → checkpoints → resume.

Contract: :func:`run` (the one front door), :func:`run_standalone`, :func:`run_oedometer`
and :func:`run_yade` build an experiment's scene, put it in a host, drive it with
Algorithm 1 (:class:`~idem_yade.runner.loop.Simulation`, or an oedometer's loading
programme, :class:`~idem_yade.experiments.loading.OedometerRun`) and write its outputs.
A run checks every parameter and input before it touches its output folder
(:func:`run_standalone`, and :func:`idem_yade.runner.yade_script.run_script` in YADE), writes a
checkpoint (:mod:`idem_yade.results.checkpoint`) every so often and when it receives
SIGINT or SIGTERM, and :func:`resume` continues it from the last one, appending to the
same ``timeseries.h5``: the series is the one an uninterrupted run writes, bit for bit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import sys
from pathlib import Path

from ..hosts.standalone import StandaloneHost
from .loop import Simulation, breakage_config, check_steps
from .sanity import check_loading

__all__ = [
    "print_progress",
    "resume",
    "resume_standalone",
    "run",
    "run_params",
    "run_standalone",
    "run_yade",
    "run_oedometer",
    "read_resume_state",
]

log = logging.getLogger(__name__)


def print_progress(info, stream=None):
    """A one-line human progress report (scripts and the CLI use it)."""
    stream = sys.stdout if stream is None else stream
    eta = info["eta"]
    eta_s = f"{eta / 60:.1f} min" if math.isfinite(eta) and eta > 90 else f"{eta:.0f} s"
    print(
        f"step {info['step']:>9,}/{info['n_steps']:,}  t = {info['time'] * 1e6:8.2f} µs  "
        f"top wall {info['top_displacement'] * 1e3:6.4f} mm  {info['top_force']:8.3f} N  "
        f"grains {info['grains']:3d}  breakages {info['breakages']:3d}  "
        f"{info['steps_per_second']:,.0f} steps/s  ETA {eta_s}",
        file=stream,
        flush=True,
    )


def run_params(setup, engine, scene=None):
    """The parameters a run records (HDF5 attributes, plot captions): the setup's, the engine and the seating
    of ``scene``'s grains (``scene.info["seating"]``, :func:`~idem_yade.experiments.seating.seat_stack`)."""
    params = setup.to_dict()
    if scene is not None and scene.info.get("seating") is not None:
        params["seating"] = scene.info["seating"].as_dict()
    params.update(engine=engine, sigma_B=setup.strength, loading_rate=setup.top_velocity,
                  **{f"{k}_interval": setup.interval(k) for k in ("check", "output", "vtk")})
    if hasattr(setup, "d0"):
        params["d0"] = setup.d0  # m: the size at which sigma_B applies (each grain's own is in grains/strength)
    if hasattr(setup, "box"):
        params["domain"] = [[0.0, 0.0, 0.0], list(setup.box)]
    return params


def _setup_fields(setup):
    return {f.name: getattr(setup, f.name) for f in dataclasses.fields(setup) if f.name != "name"}


def packing_progress_path(out_dir):
    """Where a run into ``out_dir`` without ``pack_file`` keeps its packing's progress: ``.<name>.packing.h5`` beside it."""
    out = Path(out_dir)
    return out.parent / f".{out.name}.packing.h5"


def build_scene(setup, out_dir=None):
    """``setup.build()``, an oedometer's packing keeping its progress in a file as it goes.

    The packing of an :class:`~idem_yade.experiments.oedometer.OedometerSetup` writes
    its progress (:class:`~idem_yade.results.checkpoint.ProgressFile`) to
    ``setup.packing_checkpoint()`` (``<pack_file>.partial.h5``) with ``pack_file`` set,
    else, for a run with an output folder ``out_dir``, to
    :func:`packing_progress_path` (``.<name>.packing.h5`` beside it: the folder itself
    is written only once every check has passed). An interrupted packing resumes from
    there when the same run is started again; the file is removed once the pack is
    complete.
    """
    if not hasattr(setup, "packing_checkpoint"):
        return setup.build()
    path = setup.packing_checkpoint()
    if not path and out_dir:
        path = packing_progress_path(out_dir)
        path.parent.mkdir(parents=True, exist_ok=True)
    if not path:
        return setup.build()
    from ..results.checkpoint import ProgressFile

    return setup.build(progress=ProgressFile(path))


def _checkpointer(checkpoint_every, checkpoint_seconds, on_checkpoint, checkpoint_interval=None):
    from ..results.checkpoint import Checkpointer

    # the path is set once the Recorder has chosen the folder it writes into
    return Checkpointer(Path("checkpoint.h5"), every_steps=checkpoint_every, every_seconds=checkpoint_seconds,
                        on_write=on_checkpoint, every_time=checkpoint_interval)


def cadence(setup, *, vtk=True):
    """The intervals of a run in simulated time, s (DESIGN.md §4): the :class:`Simulation`'s
    keywords and the :class:`~idem_yade.results.output.Recorder`'s."""
    return (dict(check_interval=setup.interval("check"), output_interval=setup.interval("output")),
            dict(h5_interval=setup.interval("output"), vtk_interval=setup.interval("vtk") if vtk else None,
                 vtk_every=None))


def _progress_fn(progress):
    if progress is True:
        return print_progress
    if progress is False or progress is None:
        return None
    if callable(progress):
        return progress
    raise ValueError(f"progress must be True, False or a callable(dict), got {progress!r}")


def run_standalone(setup, out_dir, *, overwrite=False, keep_partial=False, progress=True, progress_seconds=5.0,
                   n_steps=None, vtk=True, checkpoint_every=None, checkpoint_seconds=600.0, on_checkpoint=None,
                   allow_fast_wall=False, checkpoint_interval=None, **engine_kwargs):
    """Run an experiment setup with the standalone engine; write ``out_dir``; return the Simulation.

    Every parameter and input is checked first — the step count, the breakage
    configuration, the memory the grains will need, the output folder, the grains
    (built and checked for overlaps) and the time step — and only then is ``out_dir``
    touched. An ``overwrite`` of an earlier run writes beside it and replaces it when the
    run is complete (``keep_partial``: also when it stops early; see
    :class:`~idem_yade.results.output.Recorder`).

    The breakage checks, time-series rows and VTK frames fall on the multiples of the
    setup's intervals in simulated time (:meth:`setup.interval <idem_yade.experiments.setups._Common.interval>`),
    and a full run ends exactly when the top wall has travelled ``target_displacement``.

    Parameters
    ----------
    setup : ThreeParticleSetup or SingleSphereSetup
    out_dir : str or Path
    n_steps : int or None
        Steps to run (>= 0; 0 runs none); None: the setup's full run.
    progress : bool or callable(dict)
        Print progress lines, or call this with the progress dict (see :class:`Simulation`).
    checkpoint_every : int or None
        Steps between checkpoints (``<out>/checkpoint.h5``); None: by wall time only.
    checkpoint_seconds : float or None
        Wall-clock seconds between checkpoints (default 600); None: by steps only. A
        checkpoint is also written at SIGINT/SIGTERM (then
        :class:`~idem_yade.results.checkpoint.RunInterrupted` is raised) and at the end.
    checkpoint_interval : float or None
        Simulated time between checkpoints, s; None: not by simulated time.
    on_checkpoint : callable(step, path) or None
        Called after each checkpoint.
    allow_fast_wall : bool
        Run even if the loading wall moves more than a twentieth of the smallest grain in
        one step (:func:`idem_yade.runner.sanity.check_loading`, which also refuses a
        travel beyond the walls' gap and warns about a run longer than a day).
    **engine_kwargs
        For :class:`~idem_yade.mechanics.integrator.Engine` (``allow_large_dt``,
        ``allow_overlap``, ``params``, ...).
    """
    from ..results.output import CHECKPOINT_NAME, Recorder, check_output_dir

    if getattr(setup, "name", None) == "oedometer":
        return run_oedometer(setup, out_dir, overwrite=overwrite, keep_partial=keep_partial, progress=progress,
                             progress_seconds=progress_seconds, n_steps=n_steps, vtk=vtk,
                             checkpoint_every=checkpoint_every, checkpoint_seconds=checkpoint_seconds,
                             on_checkpoint=on_checkpoint, allow_fast_wall=allow_fast_wall,
                             checkpoint_interval=checkpoint_interval, **engine_kwargs)
    # 1. every check that needs no grain
    n = setup.n_steps if n_steps is None else check_steps(n_steps, "n_steps")
    config = breakage_config(setup) if setup.breakage else None
    progress_fn = _progress_fn(progress)
    ck = _checkpointer(checkpoint_every, checkpoint_seconds, on_checkpoint, checkpoint_interval)
    setup.check_memory()
    check_output_dir(out_dir, overwrite)
    # 2. the grains, the engine (overlaps, time step) and the loop
    scene = setup.build()
    check_loading(setup, scene, n_steps, allow_fast_wall=allow_fast_wall)
    host = StandaloneHost(scene, **engine_kwargs)
    run_info = dict(experiment=setup.name, setup=_setup_fields(setup), engine="standalone", out_dir=str(out_dir),
                    n_steps=n, vtk=bool(vtk), checkpoint_every=checkpoint_every,
                    checkpoint_seconds=checkpoint_seconds, checkpoint_interval=checkpoint_interval,
                    keep_partial=bool(keep_partial), engine_options=dict(engine_kwargs))
    # a full run ends when the top wall has travelled its target, whatever the (adaptive) step
    end_time = setup.target_displacement / setup.top_velocity if n_steps is None else None
    loop_cadence, rec_cadence = cadence(setup, vtk=vtk)
    sim = Simulation(host, n, config=config, **loop_cadence, progress=progress_fn, progress_seconds=progress_seconds,
                     end_time=end_time, checkpointer=ck, run_info=run_info)
    # 3. only now the output folder
    rec = Recorder(out_dir, params=run_params(setup, "standalone", scene), overwrite=overwrite, keep_partial=keep_partial,
                   **rec_cadence)
    sim.recorder = rec
    ck.path = rec.out_dir / CHECKPOINT_NAME
    with rec:
        sim.run()
    return sim


def read_resume_state(out_dir):
    """``(state, folder it writes into)`` of the last checkpoint of the run for ``out_dir``.

    Raises FileNotFoundError (no checkpoint), ValueError (damaged, or the run is
    already complete: nothing to resume).
    """
    from ..results.checkpoint import find_checkpoint, read_checkpoint

    path, folder = find_checkpoint(out_dir)
    state = read_checkpoint(path)
    sim, host = state["simulation"], state["host"]
    if sim.get("complete"):
        raise ValueError(f"the run in {out_dir} is complete (step {host['step']:,}): nothing to resume")
    return state, folder


def resume_standalone(out_dir, *, progress=True, progress_seconds=5.0, keep_partial=None, on_checkpoint=None):
    """Continue the standalone run of ``out_dir`` from its last checkpoint; returns the Simulation.

    The time series is cut back to the checkpoint's step and goes on from there; the
    result is the one the uninterrupted run writes, bit for bit. A pending overwrite
    (``.<name>.partial`` beside ``out_dir``) is resumed first and replaces the old run
    when it finishes.
    """
    from ..results.checkpoint import Checkpointer
    from ..results.output import CHECKPOINT_NAME, Recorder

    state, folder = read_resume_state(out_dir)
    run_info = state["run"]
    if run_info.get("engine") != "standalone":
        raise ValueError(f"the run in {out_dir} ran in {run_info.get('engine')!r}; resume it with idem_yade.resume")
    keep = bool(run_info.get("keep_partial", False)) if keep_partial is None else bool(keep_partial)
    progress_fn = _progress_fn(progress)
    host = StandaloneHost.from_state(state["host"])
    ck = Checkpointer(Path(folder) / CHECKPOINT_NAME, every_steps=run_info.get("checkpoint_every"),
                      every_seconds=run_info.get("checkpoint_seconds"), on_write=on_checkpoint,
                      every_time=run_info.get("checkpoint_interval"))
    rec = Recorder.resume(folder, state["recorder"], target=out_dir, keep_partial=keep)
    if run_info.get("experiment") == "oedometer":
        return _resume_oedometer(host, state, rec, ck, progress_fn, progress_seconds, out_dir)
    sim = Simulation.from_state(host, state, recorder=rec, progress=progress_fn, progress_seconds=progress_seconds,
                                checkpointer=ck)
    log.info("resuming %s at step %d of about %d", out_dir, host.step, sim._end_estimate())
    with rec:
        sim.run()
    return sim


def _resume_oedometer(host, state, rec, ck, progress_fn, progress_seconds, out_dir):
    """:func:`resume_standalone` of an oedometer: its loading programme goes on where it stopped."""
    from ..experiments.oedometer import OedometerSetup
    from ..experiments.loading import OedometerRun

    run_info = state["run"]
    setup = OedometerSetup(**run_info["setup"])
    # the programme writes the checkpoints, between its output intervals
    sim = Simulation.from_state(host, state, progress=progress_fn, progress_seconds=progress_seconds)
    run = OedometerRun.from_state(sim, setup, state["parts"]["oedometer"], max_steps=run_info.get("n_steps"))
    run.packing = None
    run.checkpointer = ck
    run.attach(rec)
    log.info("resuming the oedometer %s at step %d (stage %d of %d)", out_dir, host.step, run.stage + 1,
             len(run.stages))
    with rec:
        run.run()
    return run


def run_oedometer(setup, out_dir, *, overwrite=False, keep_partial=False, progress=True, progress_seconds=5.0,
                  n_steps=None, vtk=True, scene=None, checkpoint_every=None, checkpoint_seconds=600.0,
                  on_checkpoint=None, allow_fast_wall=False, checkpoint_interval=None, **engine_kwargs):
    """Pack (or load) an oedometer sample and run its loading programme in the standalone engine; write ``out_dir``.

    ``setup`` is an :class:`~idem_yade.experiments.oedometer.OedometerSetup`; ``scene`` (a
    packed scene, e.g. from ``setup.build()``) skips the packing; ``n_steps`` stops the
    loading early. As :func:`run_standalone`, every check comes before ``out_dir`` is
    touched. The time series gets the ``oedometer`` table
    (:data:`idem_yade.experiments.loading.OEDOMETER_COLUMNS`). Checkpoints (``checkpoint_every`` steps,
    ``checkpoint_seconds`` of wall time, SIGINT/SIGTERM, the end) are written between
    output intervals of the loading, as :func:`run_standalone` writes them, and
    :func:`resume` goes on from the last one (the packing keeps its own progress, see
    :func:`build_scene`: start the same run again). Returns the :class:`~idem_yade.experiments.loading.OedometerRun`
    (``.rows``, ``.sim.events``, ``.packing``).
    """
    from ..experiments.loading import OedometerRun, oedometer_params
    from ..results.output import CHECKPOINT_NAME, Recorder, check_output_dir

    n = None if n_steps is None else check_steps(n_steps, "n_steps")
    config = breakage_config(setup) if setup.breakage else None
    progress_fn = _progress_fn(progress)
    ck = _checkpointer(checkpoint_every, checkpoint_seconds, on_checkpoint, checkpoint_interval)
    setup.check_memory()
    check_output_dir(out_dir, overwrite)
    scene = build_scene(setup, out_dir) if scene is None else scene
    check_loading(setup, scene, n, allow_fast_wall=allow_fast_wall)
    host = StandaloneHost(scene, **engine_kwargs)
    run_info = dict(experiment=setup.name, setup=_setup_fields(setup), engine="standalone", out_dir=str(out_dir),
                    n_steps=n, vtk=bool(vtk), checkpoint_every=checkpoint_every,
                    checkpoint_seconds=checkpoint_seconds, checkpoint_interval=checkpoint_interval,
                    keep_partial=bool(keep_partial), engine_options=dict(engine_kwargs))
    loop_cadence, rec_cadence = cadence(setup, vtk=vtk)
    sim = Simulation(host, 0, config=config, **loop_cadence, progress=progress_fn, progress_seconds=progress_seconds,
                     run_info=run_info)
    run = OedometerRun(sim, setup, max_steps=n)
    run.packing = scene.info.get("packing")
    params = oedometer_params(setup, scene, run_params(setup, "standalone"))
    rec = Recorder(out_dir, params=params, overwrite=overwrite, keep_partial=keep_partial, **rec_cadence,
                   shapes=bool(getattr(setup, "record_shapes", True)))
    run.attach(rec)
    ck.path = rec.out_dir / CHECKPOINT_NAME
    run.checkpointer = ck
    with rec:
        run.run()
    return run

#: The YADE script of each experiment, in ``yade_scripts/``.
YADE_SCRIPTS = {"three_particle": "three_particle.py", "single_sphere": "single_sphere.py", "plates": "plates.py",
                "oedometer": "oedometer.py"}


def run_yade(setup, out_dir, *, overwrite=False, n_steps=None, extra=(), keep_partial=False, allow_large_dt=False,
             checkpoint_every=None, checkpoint_seconds=None, allow_fast_wall=False, checkpoint_interval=None):
    """Run an experiment setup in YADE (``yade -n -x yade_scripts/<experiment>.py``); return its exit code.

    Every parameter of ``setup`` that differs from its class's default is passed as
    ``--name=value``, as are the run options given here (``n_steps`` as ``--steps``: 0
    runs no step, as in the standalone engine); ``extra`` adds more script arguments.
    The script checks them all before it touches ``out_dir``. Raises
    FileNotFoundError when the ``yade`` executable is not on PATH.
    """
    yade, script = _yade_script(setup.name)
    cmd = [yade, "-n", "-x", str(script), f"--out={out_dir}"]
    for flag, on in (("overwrite", overwrite), ("keep_partial", keep_partial), ("allow_large_dt", allow_large_dt),
                     ("allow_fast_wall", allow_fast_wall)):
        if on:
            cmd.append(f"--{flag}=1")
    if n_steps is not None:
        cmd.append(f"--steps={check_steps(n_steps, 'n_steps')}")
    for name, value in (("checkpoint_every", checkpoint_every), ("checkpoint_seconds", checkpoint_seconds),
                        ("checkpoint_interval", checkpoint_interval)):
        if value is not None:
            cmd.append(f"--{name}={value}")
    for f in dataclasses.fields(setup):
        value = getattr(setup, f.name)
        if f.name == "name" or value == f.default:
            continue
        text = " ".join(repr(float(v)) for v in value) if isinstance(value, tuple) else str(value)
        cmd += [f"--{f.name}={text}"]
    cmd += [str(a) for a in extra]
    return _call_yade(cmd)


def _call_yade(cmd):
    """Run the YADE child ``cmd``; return its exit code, forwarding SIGINT and SIGTERM to it.

    The child runs in its own process group, so that a Ctrl-C at the terminal reaches it
    once, through this wrapper (a second one stops it at once, as in YADE itself). On
    SIGINT/SIGTERM the child writes its checkpoint and exits 130/143, and that is the
    code returned; a child ended by a signal gives 128 + the signal's number. The child
    is asked (``PR_SET_PDEATHSIG``, Linux) to get SIGTERM if the wrapper dies first, and
    one still running when this returns for any other reason is killed: no orphan.
    """
    import signal
    import subprocess
    import threading

    print("running:", " ".join(cmd), flush=True)
    env = dict(os.environ, IDEM_YADE_CLI="1")  # the script's advice then names the command-line flags too
    proc = subprocess.Popen(cmd, start_new_session=True, preexec_fn=_term_with_parent, env=env)

    def forward(signum, frame):
        log.info("forwarding %s to YADE (pid %d)", signal.Signals(signum).name, proc.pid)
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signum)

    main = threading.current_thread() is threading.main_thread()
    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        code = proc.wait()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if proc.poll() is None:  # an exception here (not a signal: those are forwarded)
            proc.kill()
            proc.wait()
    return 128 - code if code < 0 else code


def _term_with_parent():
    """In the child, before exec: SIGTERM when the parent dies (Linux ``prctl(PR_SET_PDEATHSIG)``; else nothing)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, 15)  # PR_SET_PDEATHSIG = 1, SIGTERM = 15
    except (OSError, AttributeError):
        pass


def _yade_script(experiment):
    import shutil

    yade = shutil.which("yade")
    if yade is None:
        raise FileNotFoundError("the 'yade' executable is not on PATH (apt-get install yade, or bash tools/setup.sh)")
    return yade, Path(__file__).resolve().parents[2] / "yade_scripts" / YADE_SCRIPTS[experiment]


def _plot(out_dir, plots):
    if plots:
        from ..results.plots import plot_all

        paths = plot_all(out_dir)
        log.info("%d figures in %s", len(paths), Path(out_dir) / "plots")


def resume(out_dir, *, progress=True, keep_partial=None, plots=True):
    """Continue the run of ``out_dir`` from its last checkpoint, in the engine it ran in.

    Standalone: returns the :class:`Simulation` (:func:`resume_standalone`; an
    oedometer's loading programme, which holds it as ``.sim``); YADE: runs the
    experiment's script with ``resume=1`` and returns its exit code. ``plots``: write the
    figures into ``out_dir/plots/`` at the end, as the ``idem-yade`` command does.
    """
    state, _ = read_resume_state(out_dir)
    engine = state["run"].get("engine")
    if engine == "standalone":
        result = resume_standalone(out_dir, progress=progress, keep_partial=keep_partial)
        _plot(out_dir, plots)
        return result
    if engine == "yade":
        yade, script = _yade_script(state["run"]["experiment"])
        shape = (state["run"].get("engine_options") or {}).get("shape", "levelset")
        cmd = [yade, "-n", "-x", str(script), f"--out={out_dir}", "--resume=1", f"--shape={shape}"]
        if keep_partial is not None:
            cmd.append(f"--keep_partial={int(bool(keep_partial))}")
        if not plots:
            cmd.append("--plots=0")
        return _call_yade(cmd)
    raise ValueError(f"the checkpoint of {out_dir} names an unknown engine {engine!r}")


def run(setup, out_dir, *, engine="standalone", overwrite=False, n_steps=None, progress=True, plots=True, **options):
    """Run an experiment setup and write ``out_dir`` (``timeseries.h5``, ``vtk/``, ``plots/``); the one front door.

    Parameters
    ----------
    setup : ThreeParticleSetup, SingleSphereSetup, PlatesSetup or OedometerSetup
        The experiment (:mod:`idem_yade.experiments`).
    out_dir : str or Path
        The output folder; it must not exist unless ``overwrite``.
    engine : {"standalone", "yade"}
        ``"standalone"`` runs here and returns the :class:`Simulation` (an oedometer: its
        :class:`~idem_yade.experiments.loading.OedometerRun`); ``"yade"`` runs the
        experiment's script in the ``yade`` executable and returns its exit code.
    n_steps : int or None
        Stop after this many steps (a short run; 0 runs none); None: the setup's full run.
    plots : bool
        Write the figures into ``out_dir/plots/*.png`` at the end, as the ``idem-yade``
        command does (:func:`idem_yade.results.plot_all`); False: none (draw them later
        with ``plot_all(out_dir)``).
    **options
        ``keep_partial``, ``checkpoint_every``, ``checkpoint_seconds``, ``checkpoint_interval`` (both engines),
        ``allow_large_dt`` (both), and the engine's own (:func:`run_standalone`,
        :func:`run_yade`).
    """
    if engine == "standalone":
        result = run_standalone(setup, out_dir, overwrite=overwrite, progress=progress, n_steps=n_steps, **options)
        _plot(out_dir, plots)
        return result
    if engine == "yade":
        if not plots:
            options["extra"] = [*options.get("extra", ()), "--plots=0"]
        return run_yade(setup, out_dir, overwrite=overwrite, n_steps=n_steps, **options)
    raise ValueError(f"engine must be 'standalone' or 'yade', got {engine!r}")
