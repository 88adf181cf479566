"""The assembly of a run: set-up → scene → host → programme → outputs → checkpoints → resume.

Contract: :func:`assemble` is the one assembly of a new run and :func:`assemble_resume`
of a resumed one, for either host: it is given a *hosting*, which makes the host from
the scene (:class:`StandaloneHosting` here; inside YADE,
:class:`idem_yade.runner.yade_script.YadeHosting`), and returns a :class:`Run` (the
host, Algorithm 1 (:class:`~idem_yade.runner.loop.Simulation`), an oedometer's loading
programme (:class:`~idem_yade.experiments.loading.OedometerRun`), the outputs and the
checkpoints) whose :meth:`Run.go` runs it. Everything that starts a run goes through
them: :func:`run` (the one front door, :func:`idem_yade.run`, the ``idem-yade``
command), :func:`run_standalone`, :func:`run_oedometer`, :func:`resume_standalone`, and
in YADE :func:`idem_yade.runner.yade_script.run_script` (the scripts in
``yade_scripts/``, which :func:`run_yade` and :func:`resume` start). A run checks every
parameter and input before it touches its output folder, writes a checkpoint
(:mod:`idem_yade.results.checkpoint`) every so often and when it receives SIGINT or
SIGTERM, and :func:`resume` continues it from the last one, appending to the same
``timeseries.h5``: the series is the one an uninterrupted run writes, bit for bit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import sys
import time
from pathlib import Path

from ..hosts.standalone import StandaloneHost
from .loop import Simulation, breakage_config, check_steps
from .sanity import check_loading

__all__ = [
    "Run",
    "StandaloneHosting",
    "assemble",
    "assemble_resume",
    "build_scene",
    "print_progress",
    "read_resume_state",
    "resume",
    "resume_standalone",
    "run",
    "run_oedometer",
    "run_params",
    "run_standalone",
    "run_yade",
]

log = logging.getLogger(__name__)


def print_progress(info, stream=None):
    """A one-line human progress report (scripts and the CLI use it)."""
    stream = sys.stdout if stream is None else stream
    eta = info["eta"]
    eta_s = f"{eta / 60:.1f} min" if math.isfinite(eta) and eta > 90 else f"{eta:.0f} s"
    fines = f" (+{info['fine_bodies']} fine)" if info.get("fine_bodies") else ""
    print(
        f"step {info['step']:>9,}/{info['n_steps']:,}  t = {info['time'] * 1e6:8.2f} µs  "
        f"top wall {info['top_displacement'] * 1e3:6.4f} mm  {info['top_force']:8.3f} N  "
        f"grains {info['grains']:3d}{fines}  breakages {info['breakages']:3d}  "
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


# ---------------------------------------------------------------------------------------
# the one assembly: set-up → scene → host → programme → outputs → checkpoints → resume
# ---------------------------------------------------------------------------------------

class StandaloneHosting:
    """The standalone engine as the host of a run (:class:`~idem_yade.hosts.standalone.StandaloneHost`).

    What :func:`assemble` and :func:`assemble_resume` are given to make the host of a
    run; inside YADE they are given :class:`idem_yade.runner.yade_script.YadeHosting`
    instead, which has the same four members.

    Attributes
    ----------
    engine : str
        The host's name in the run's records (``"standalone"``).
    options : dict
        The keywords of :class:`~idem_yade.mechanics.integrator.Engine` (``allow_large_dt``,
        ``allow_overlap``, ``params``, ...), recorded as the checkpoint's ``engine_options``.
    """

    engine = "standalone"

    def __init__(self, **engine_kwargs):
        self.options = dict(engine_kwargs)

    def make(self, scene, setup):
        """The host of a new run: ``scene`` (built from ``setup``) in the standalone engine."""
        return StandaloneHost(scene, **self.options)

    def restore(self, state):
        """The host of a resumed run, from its checkpoint's ``host`` part."""
        return StandaloneHost.from_state(state)

    def progress(self, host, report):
        """The progress callable the loop is given (``report``, or None for no progress lines)."""
        return report


@dataclasses.dataclass
class Run:
    """An assembled run, ready to go: what :func:`assemble` and :func:`assemble_resume` return.

    Attributes
    ----------
    setup : ThreeParticleSetup, SingleSphereSetup, PlatesSetup or OedometerSetup
        The experiment (for a resumed run: rebuilt from its checkpoint).
    host : StandaloneHost or YadeSimHost
        The host of Algorithm 1.
    sim : Simulation
        Algorithm 1 over the host.
    programme : OedometerRun or None
        The loading programme that drives ``sim`` (an oedometer's stages,
        :class:`~idem_yade.experiments.loading.OedometerRun`); None: ``sim`` runs at the
        set-up's wall speed to its end.
    recorder : Recorder or None
        The outputs (None: a run without an output folder, as ``out=`` in a YADE script).
    checkpointer : Checkpointer or None
        The checkpoints (``<out>/checkpoint.h5``; None without outputs).
    scene : Scene or None
        The scene built for a new run (None for a resumed one).
    build_seconds : float
        Wall-clock time spent building the scene and the host, s.
    """

    setup: object
    host: object
    sim: Simulation
    programme: object = None
    recorder: object = None
    checkpointer: object = None
    scene: object = None
    build_seconds: float = 0.0

    @property
    def result(self):
        """What the run returns: the :class:`Simulation`, or the loading programme that holds it (``.sim``)."""
        return self.sim if self.programme is None else self.programme

    def go(self):
        """Run to the end and close the outputs (complete, interrupted or failed); returns :attr:`result`.

        The outputs are closed as :meth:`Recorder.__exit__ <idem_yade.results.output.Recorder.__exit__>`
        says: an interrupted run (SIGINT/SIGTERM, after its checkpoint) keeps its folder
        for :func:`resume`, a failed overwrite leaves the old run in place.
        """
        with self.recorder if self.recorder is not None else contextlib.nullcontext():
            self.result.run()
        return self.result

    def _connect(self, recorder, checkpointer):
        """The outputs and checkpoints joined to the loop (or, with a programme, to the programme)."""
        self.recorder, self.checkpointer = recorder, checkpointer
        if recorder is None:
            return self
        if self.programme is not None:
            self.programme.attach(recorder)  # the programme writes the checkpoints, between its output intervals
            self.programme.checkpointer = checkpointer
        else:
            self.sim.recorder = recorder
            self.sim.checkpointer = checkpointer
        return self


def _run_info(setup, out_dir, hosting, n_steps, *, vtk, checkpoint_every, checkpoint_seconds, checkpoint_interval,
              keep_partial):
    """What a run's checkpoints record of how it was started (:func:`assemble_resume` goes on with it)."""
    return dict(experiment=setup.name, setup=_setup_fields(setup), engine=hosting.engine, out_dir=str(out_dir or ""),
                n_steps=n_steps, vtk=bool(vtk), checkpoint_every=checkpoint_every,
                checkpoint_seconds=checkpoint_seconds, checkpoint_interval=checkpoint_interval,
                keep_partial=bool(keep_partial), engine_options=dict(hosting.options))


def assemble(setup, out_dir, hosting, *, n_steps=None, overwrite=False, keep_partial=False, progress=True,
             progress_seconds=5.0, vtk=True, scene=None, checkpoint_every=None, checkpoint_seconds=600.0,
             checkpoint_interval=None, on_checkpoint=None, allow_fast_wall=False, parts=None):
    """Assemble a new run of ``setup`` in a host: set-up → scene → host → programme → outputs → checkpoints.

    The one assembly of a run: :func:`run_standalone` (the CLI, :func:`idem_yade.run`)
    and :func:`idem_yade.runner.yade_script.run_script` (the YADE scripts) call it, each
    with its ``hosting``; :func:`assemble_resume` is its counterpart for a resumed run.
    Every check comes first — the step count, the breakage configuration, the checkpoint
    cadence, the memory the grains will need and the output folder; then the grains
    (built, :func:`build_scene`, and checked against the loading,
    :func:`~idem_yade.runner.sanity.check_loading`) and the host (overlaps, time step) —
    and only then is ``out_dir`` touched. Call :meth:`Run.go` to run it.

    Parameters
    ----------
    setup : ThreeParticleSetup, SingleSphereSetup, PlatesSetup or OedometerSetup
    out_dir : str, Path or None
        The output folder; None or ``""``: no outputs and no checkpoints.
    hosting : StandaloneHosting or YadeHosting
        Makes the host: ``hosting.make(scene, setup)``; ``hosting.engine`` and
        ``hosting.options`` are recorded; ``hosting.progress(host, report)`` gives the
        loop its progress callable.
    n_steps : int or None
        Steps to run (>= 0; 0 runs none); None: the setup's full run (to the target
        displacement; an oedometer: its whole loading programme).
    progress : bool or callable(dict)
        Print progress lines (:func:`print_progress`), or call this with the progress dict.
    vtk : bool
        Write VTK frames at the setup's ``vtk`` interval.
    scene : Scene or None
        An already built scene (e.g. a loaded pack): skips :func:`build_scene`.
    checkpoint_every, checkpoint_seconds, checkpoint_interval : int, float or None
        Steps, wall-clock seconds and simulated seconds between checkpoints (see
        :func:`run_standalone`); on_checkpoint : callable(step, path) is called after each.
    allow_fast_wall : bool
        See :func:`~idem_yade.runner.sanity.check_loading`.
    parts : callable(host, saved) -> dict, or None
        More parts of the run's state, made with the host and written into its
        checkpoints (``saved``: the checkpoint's parts on a resume, None here), e.g. a
        YADE script's summary rows.

    Returns
    -------
    Run
    """
    from ..results.output import CHECKPOINT_NAME, Recorder, check_output_dir

    oedometer = setup.name == "oedometer"
    # 1. every check that needs no grain
    max_steps = None if n_steps is None else check_steps(n_steps, "n_steps")
    n = setup.n_steps if max_steps is None else max_steps
    config = breakage_config(setup) if setup.breakage else None
    report = _progress_fn(progress)
    ck = _checkpointer(checkpoint_every, checkpoint_seconds, on_checkpoint, checkpoint_interval) if out_dir else None
    setup.check_memory()
    if out_dir:
        check_output_dir(out_dir, overwrite)
    # 2. the grains, the host (overlaps, time step) and the loop
    t0 = time.perf_counter()
    scene = build_scene(setup, out_dir or None) if scene is None else scene
    check_loading(setup, scene, max_steps, allow_fast_wall=allow_fast_wall)
    host = hosting.make(scene, setup)
    build_seconds = time.perf_counter() - t0
    more = parts(host, None) if parts is not None else {}
    run_info = _run_info(setup, out_dir, hosting, max_steps if oedometer else n, vtk=vtk,
                         checkpoint_every=checkpoint_every, checkpoint_seconds=checkpoint_seconds,
                         checkpoint_interval=checkpoint_interval, keep_partial=keep_partial)
    # a full run ends when the top wall has travelled its target, whatever the (adaptive) step
    end_time = setup.target_displacement / setup.top_velocity if max_steps is None and not oedometer else None
    loop_cadence, rec_cadence = cadence(setup, vtk=vtk)
    sim = Simulation(host, 0 if oedometer else n, config=config, **loop_cadence,
                     progress=hosting.progress(host, report), progress_seconds=progress_seconds, end_time=end_time,
                     run_info=run_info)
    sim.parts.update(more)
    programme = None
    if oedometer:  # the oedometer's stages over the same Algorithm-1 loop (idem_yade.experiments.loading)
        from ..experiments.loading import OedometerRun

        programme = OedometerRun(sim, setup, max_steps=max_steps)
        programme.packing = scene.info.get("packing")
    run = Run(setup, host, sim, programme, scene=scene, build_seconds=build_seconds)
    if not out_dir:
        return run
    # 3. only now the output folder
    params = run_params(setup, hosting.engine, scene)
    if oedometer:
        from ..experiments.loading import oedometer_params

        params = oedometer_params(setup, scene, params)
    rec = Recorder(out_dir, params=params, overwrite=overwrite, keep_partial=keep_partial, **rec_cadence,
                   shapes=bool(getattr(setup, "record_shapes", True)))
    ck.path = rec.out_dir / CHECKPOINT_NAME
    return run._connect(rec, ck)


def assemble_resume(out_dir, hosting, *, progress=True, progress_seconds=5.0, keep_partial=None, on_checkpoint=None,
                    parts=None, experiment=None, checkpoint=None):
    """Assemble the run of ``out_dir`` again from its last checkpoint: :func:`assemble`'s counterpart.

    The host (``hosting.restore``), the loop (:meth:`Simulation.from_state`), the loading
    programme where it stopped, the outputs (the time series cut back to the
    checkpoint's step, :meth:`Recorder.resume <idem_yade.results.output.Recorder.resume>`)
    and the checkpoints, at the cadence the run was started with. :meth:`Run.go` then
    writes what the uninterrupted run writes, bit for bit.

    Parameters
    ----------
    out_dir : str or Path
    hosting : StandaloneHosting or YadeHosting
        Must be the engine the run ran in (ValueError otherwise).
    keep_partial : bool or None
        None: as the run was started.
    parts : callable(host, saved) -> dict, or None
        As in :func:`assemble`; ``saved`` holds the checkpoint's parts.
    experiment : str or None
        The experiment the run must be (ValueError otherwise); None: any.
    checkpoint : (dict, Path) or None
        :func:`read_resume_state` of ``out_dir``, if already read.

    Returns
    -------
    Run
    """
    from ..experiments.setups import setup_from_dict
    from ..results.checkpoint import Checkpointer
    from ..results.output import CHECKPOINT_NAME, Recorder

    state, folder = read_resume_state(out_dir) if checkpoint is None else checkpoint
    run_info = state["run"]
    if run_info.get("engine") != hosting.engine:
        raise ValueError(f"the run in {out_dir} ran in the {run_info.get('engine')!r} engine, not "
                         f"{hosting.engine!r}; resume it with idem_yade.resume (idem-yade resume)")
    if experiment is not None and run_info.get("experiment") != experiment:
        raise ValueError(f"the run in {out_dir} is a {run_info.get('experiment')!r} run, not {experiment!r}")
    keep = bool(run_info.get("keep_partial", False)) if keep_partial is None else bool(keep_partial)
    report = _progress_fn(progress)
    setup = setup_from_dict(run_info["experiment"], run_info["setup"])
    oedometer = setup.name == "oedometer"
    host = hosting.restore(state["host"])
    more = parts(host, state.get("parts") or {}) if parts is not None else {}
    ck = Checkpointer(Path(folder) / CHECKPOINT_NAME, every_steps=run_info.get("checkpoint_every"),
                      every_seconds=run_info.get("checkpoint_seconds"), on_write=on_checkpoint,
                      every_time=run_info.get("checkpoint_interval"))
    rec = Recorder.resume(folder, state["recorder"], target=out_dir, keep_partial=keep)
    sim = Simulation.from_state(host, state, progress=hosting.progress(host, report),
                                progress_seconds=progress_seconds)
    sim.parts.update(more)
    programme = None
    if oedometer:  # the loading programme goes on in the stage it stopped in
        from ..experiments.loading import OedometerRun

        programme = OedometerRun.from_state(sim, setup, state["parts"]["oedometer"], max_steps=run_info.get("n_steps"))
        programme.packing = None
    return Run(setup, host, sim, programme)._connect(rec, ck)


def _need_out(out_dir):
    if out_dir is None or str(out_dir) == "":
        raise ValueError(f"a standalone run needs an output folder, got out_dir={out_dir!r}")


def run_standalone(setup, out_dir, *, overwrite=False, keep_partial=False, progress=True, progress_seconds=5.0,
                   n_steps=None, vtk=True, scene=None, checkpoint_every=None, checkpoint_seconds=600.0,
                   on_checkpoint=None, allow_fast_wall=False, checkpoint_interval=None, **engine_kwargs):
    """Run an experiment setup with the standalone engine; write ``out_dir``; return the Simulation.

    :func:`assemble` with the standalone engine (:class:`StandaloneHosting`), then
    :meth:`Run.go`. Every parameter and input is checked first — the step count, the
    breakage configuration, the memory the grains will need, the output folder, the
    grains (built and checked for overlaps) and the time step — and only then is
    ``out_dir`` touched. An ``overwrite`` of an earlier run writes beside it and replaces
    it when the run is complete (``keep_partial``: also when it stops early; see
    :class:`~idem_yade.results.output.Recorder`).

    The breakage checks, time-series rows and VTK frames fall on the multiples of the
    setup's intervals in simulated time (:meth:`setup.interval <idem_yade.experiments.setups._Common.interval>`),
    and a full run ends exactly when the top wall has travelled ``target_displacement``.
    An :class:`~idem_yade.experiments.oedometer.OedometerSetup` runs its loading
    programme (see :func:`run_oedometer`) and returns it instead.

    Parameters
    ----------
    setup : ThreeParticleSetup, SingleSphereSetup, PlatesSetup or OedometerSetup
    out_dir : str or Path
    n_steps : int or None
        Steps to run (>= 0; 0 runs none); None: the setup's full run.
    progress : bool or callable(dict)
        Print progress lines, or call this with the progress dict (see :class:`Simulation`).
    scene : Scene or None
        An already built scene (e.g. an oedometer's packed sample): skips the building.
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
    _need_out(out_dir)
    return assemble(setup, out_dir, StandaloneHosting(**engine_kwargs), n_steps=n_steps, overwrite=overwrite,
                    keep_partial=keep_partial, progress=progress, progress_seconds=progress_seconds, vtk=vtk,
                    scene=scene, checkpoint_every=checkpoint_every, checkpoint_seconds=checkpoint_seconds,
                    checkpoint_interval=checkpoint_interval, on_checkpoint=on_checkpoint,
                    allow_fast_wall=allow_fast_wall).go()


def run_oedometer(setup, out_dir, **options):
    """Pack (or load) an oedometer sample and run its loading programme in the standalone engine; write ``out_dir``.

    ``setup`` is an :class:`~idem_yade.experiments.oedometer.OedometerSetup`; the options
    are :func:`run_standalone`'s: ``scene`` (a packed scene, e.g. from ``setup.build()``)
    skips the packing; ``n_steps`` stops the loading early. As :func:`run_standalone`,
    every check comes before ``out_dir`` is touched. The time series gets the
    ``oedometer`` table (:data:`idem_yade.experiments.loading.OEDOMETER_COLUMNS`).
    Checkpoints (``checkpoint_every`` steps, ``checkpoint_seconds`` of wall time,
    SIGINT/SIGTERM, the end) are written between output intervals of the loading, and
    :func:`resume` goes on from the last one (the packing keeps its own progress, see
    :func:`build_scene`: start the same run again). Returns the
    :class:`~idem_yade.experiments.loading.OedometerRun` (``.rows``, ``.sim.events``,
    ``.packing``).
    """
    if getattr(setup, "name", None) != "oedometer":
        raise ValueError(f"run_oedometer runs an OedometerSetup, got {type(setup).__name__}; use run_standalone")
    return run_standalone(setup, out_dir, **options)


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

    :func:`assemble_resume` with the standalone engine, then :meth:`Run.go`. The time
    series is cut back to the checkpoint's step and goes on from there; the result is
    the one the uninterrupted run writes, bit for bit (an oedometer: its loading
    programme goes on where it stopped, and that is returned). A pending overwrite
    (``.<name>.partial`` beside ``out_dir``) is resumed first and replaces the old run
    when it finishes.
    """
    run = assemble_resume(out_dir, StandaloneHosting(), progress=progress, progress_seconds=progress_seconds,
                          keep_partial=keep_partial, on_checkpoint=on_checkpoint)
    log.info("resuming %s at step %d of about %d", out_dir, run.host.step, run.sim._end_estimate())
    return run.go()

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
