"""Algorithm 1 around any host: step, check breakage, replace broken grains, record (DESIGN.md §5–7).

Contract: :class:`Simulation` drives a *host* — the standalone engine
(:class:`~idem_yade.hosts.standalone.StandaloneHost`) or YADE (:class:`idem_yade.hosts.yade_host.YadeSimHost`) — through
one loop that is the same for both: advance to the next check or output step, record a
snapshot, check every grain in contact against its strength and replace the broken ones
by their fragments (carrying strength, parent and generation forward), and report
progress. A host implements the small :class:`~idem_yade.hosts.base.Host` protocol; everything else here is
shared, so the two engines break grains and write outputs identically.

A run checks every parameter and input before it touches its output folder
(:func:`run_standalone`, and :func:`idem_yade.yade_run.run_script` in YADE), writes a
checkpoint (:mod:`idem_yade.results.checkpoint`) every so often and when it receives
SIGINT or SIGTERM, and :func:`resume` continues it from the last one, appending to the
same ``timeseries.h5``: the series is the one an uninterrupted run writes, bit for bit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import sys
import time as _time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .breakage import breaker as _bk
from .hosts.standalone import StandaloneHost
from .mechanics.contact import spot_link_distance
from .particles.frames import matrix_to_quat, quat_to_matrix

__all__ = [
    "BreakEvent",
    "Simulation",
    "breakage_config",
    "check_steps",
    "print_progress",
    "resume",
    "resume_standalone",
    "run",
    "run_params",
    "run_standalone",
    "run_yade",
    "read_resume_state",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BreakEvent:
    """One breakage: which grain, into which new ones, with what stresses."""

    step: int
    time: float
    parent: int
    fragments: tuple
    masses: tuple
    sigma_v: float
    sigma_T: float
    mechanism: str
    n_couples: int
    result: object  # breakage.BreakResult


def check_steps(value, name="n_steps"):
    """A number of steps as an int >= 0; ValueError naming ``name`` and the value otherwise (NaN, 1.5, -5, True)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer, float, np.floating)):
        raise ValueError(f"{name} must be a whole number of steps >= 0, got {value!r}")
    if isinstance(value, (float, np.floating)) and not (math.isfinite(value) and float(value).is_integer()):
        raise ValueError(f"{name} must be a whole number of steps >= 0, got {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be >= 0 steps, got {value!r}")
    return int(value)


def breakage_config(setup, **overrides):
    """The :class:`~idem_yade.breakage.breaker.BreakageConfig` of an experiment setup."""
    kw = dict(strength=setup.strength, weibull_m=setup.weibull_modulus,
              min_fragment_voxels=int(getattr(setup, "min_fragment_voxels", 64)))
    kw.update(overrides)
    return _bk.BreakageConfig(**kw)


# ---------------------------------------------------------------------------------------
# the loop
# ---------------------------------------------------------------------------------------


class Simulation:
    """Algorithm 1 over a host, with outputs.

    Parameters
    ----------
    host : Host
    n_steps : int
        Steps to run (the top wall's travel / (speed dt) for the experiments).
    config : BreakageConfig or None
        None: no breakage.
    check_every, output_every : int
        Steps between breakage checks and between time-series rows.
    recorder : idem_yade.results.output.Recorder or None
    progress : callable(dict) or None
        Called about every ``progress_seconds`` with step, time, n_steps, top-wall
        displacement and force, grain count, steps/s.
    end_time : float or None, keyword-only
        Also run until the host's time reaches this, s: when the adaptive time step
        (:mod:`idem_yade.mechanics.timestep`) goes below ``dt``, ``n_steps`` steps cover
        less time, and the run goes on past them (the experiments pass the top wall's
        travel time, so that it travels ``target_displacement``).
    checkpointer : idem_yade.results.checkpoint.Checkpointer or None
        Writes :meth:`get_state` every so often and at SIGINT/SIGTERM (then the run stops
        with :class:`~idem_yade.results.checkpoint.RunInterrupted`), and once more when
        the run is complete. Checkpoints are taken at the check and output steps the loop
        stops at anyway, so they do not change the run.
    run_info : dict or None
        What the run was started with (experiment, setup parameters, engine, options),
        stored in each checkpoint's ``run`` group for :func:`resume`.

    Attributes
    ----------
    rngs : dict
        ``{name: numpy.random.Generator}`` of every random draw the run makes as it goes;
        their states go into the checkpoints (none by default: the loop is deterministic).
    fines : object or None
        The run's fines record, saved in the checkpoints' ``fines`` slot (through its
        ``get_state``/``set_state`` if it has them).
    parts : dict
        ``{name: object}`` of helpers whose ``get_state()`` goes into the checkpoints'
        ``parts`` group (e.g. the YADE scripts' summary); the driver that resumes a run
        hands each its ``set_state``.
    """

    def __init__(self, host, n_steps, *, config=None, check_every=200, output_every=1000,
                 recorder=None, progress=None, progress_seconds=5.0, end_time=None, checkpointer=None, run_info=None):
        n_steps = check_steps(n_steps, "n_steps")
        if end_time is not None and not (math.isfinite(float(end_time)) and float(end_time) >= 0.0):
            raise ValueError(f"end_time must be a finite time >= 0 s, got {end_time!r}")
        for name, v in (("check_every", check_every), ("output_every", output_every)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a whole number of steps >= 1, got {v!r}")
        p = float(progress_seconds)
        if not (math.isfinite(p) and p >= 0.0):
            raise ValueError(f"progress_seconds must be a finite time >= 0 s, got {progress_seconds!r}")
        self.host = host
        self.n_steps = int(n_steps)
        self.end_time = None if end_time is None else float(end_time)
        self._end = None  # the step the loop runs to (moved on when the adaptive step falls short of end_time)
        self.config = config
        self.check_every = int(check_every)
        self.output_every = int(output_every)
        self.recorder = recorder
        self.progress = progress
        self.progress_seconds = p
        self.checkpointer = checkpointer
        self.run_info = {} if run_info is None else dict(run_info)
        self.rngs = {}
        self.fines = None
        self.parts = {}
        self._resumed = False
        self._complete = False
        self._n_events_before = 0  # breakages before the resume
        self.events = []
        #: ids of grains that met the criterion but were too small to split
        self.unresolved = set()
        self.timings = {"contact": 0.0, "breakage": 0.0, "output": 0.0}
        self._start_step = host.step
        self._top_start = None
        if host.top_wall is not None:
            ids, pos, *_ = host.wall_state()
            self._top_start = pos[list(ids).index(host.top_wall)].copy()

    # ------------------------------------------------------------------ breakage
    def check_breakage(self):
        """Check every grain in contact; replace the broken ones. Returns the new events."""
        contacts = self.host.contacts()
        if contacts is None or not contacts.has_details:
            raise RuntimeError("breakage check needs the contact details of the last step")
        new_events = []
        for view in self.host.bodies():
            try:
                nodes = contacts.node_forces(view.id)
            except KeyError:
                continue
            if nodes.n == 0:
                continue
            strength = float(view.meta.get("strength", self.config.strength))
            check = _bk.check_criterion(view.particle, pos=view.pos, points=nodes.point, forces=nodes.force,
                                        strength=strength, config=self.config)
            if not check.failed:
                continue
            # one load per connected spot of contact, with its patch radius (DESIGN.md §5)
            patches = contacts.patches(view.id, link_distance=spot_link_distance(view.particle.node_spacing))
            res = _bk.break_particle(
                view.particle, pos=view.pos, rot=quat_to_matrix(view.quat), vel=view.vel, angvel=view.angvel,
                patch_points=patches.point, patch_forces=patches.force, patch_radii=patches.radius,
                node_points=nodes.point, node_forces=nodes.force, strength=strength, config=self.config,
            )
            if not res.broken:
                if res.reason.startswith("grain too small") and view.id not in self.unresolved:
                    # below the resolution of the method: it carries load it cannot break under
                    self.unresolved.add(view.id)
                    log.warning("step %d: grain %d exceeds its strength but is too small to split (%s); "
                                "forces on it are bounded only by the contact springs", self.host.step,
                                view.id, res.reason)
                else:
                    log.info("grain %d meets the criterion but does not break: %s", view.id, res.reason)
                continue
            gen = int(view.meta.get("generation", 0)) + 1
            frags = [
                dict(
                    particle=f.particle, pos=f.pos, quat=matrix_to_quat(f.rot), vel=f.vel, angvel=f.angvel,
                    meta={"parent": view.id, "generation": gen, "original": view.meta.get("original", view.id),
                          "strength": float(f.strength)},
                )
                for f in res.fragments
            ]
            new_ids = self.host.replace(view.id, frags)
            ev = BreakEvent(
                step=self.host.step, time=self.host.time, parent=view.id, fragments=tuple(new_ids),
                masses=tuple(float(f.mass) for f in res.fragments), sigma_v=float(res.stresses.von_mises),
                sigma_T=float(res.stresses.tresca), mechanism=res.mechanism, n_couples=len(res.couples), result=res,
            )
            log.info("step %d: grain %d broke (%s) into %s", ev.step, ev.parent, ev.mechanism, list(new_ids))
            new_events.append(ev)
            if self.recorder is not None:
                self.recorder.record_event(ev.step, ev.time, ev.parent, list(ev.fragments), list(ev.masses),
                                           ev.sigma_v, ev.sigma_T, ev.mechanism, n_couples=ev.n_couples)
        self.events.extend(new_events)
        return new_events

    # ------------------------------------------------------------------ loop
    def _record(self, force=False):
        if self.recorder is None:
            return
        t = _time.perf_counter()
        if force or self.recorder.wants(self.host.step):
            self.recorder.record(self.host.snapshot(), self.host.particles(), force=force)
        self.timings["output"] += _time.perf_counter() - t

    def run(self):
        """Run to ``n_steps``; returns the list of :class:`BreakEvent`. Outputs are flushed as it goes.

        With a :attr:`checkpointer`, SIGINT and SIGTERM write a checkpoint at the next
        check or output step and stop the run with
        :class:`~idem_yade.results.checkpoint.RunInterrupted`.
        """
        ck = self.checkpointer
        with ck.signals() if ck is not None else contextlib.nullcontext():
            return self._run()

    def _run(self):
        host = self.host
        if self._end is None:
            self._end = self._start_step + self.n_steps
        end = self._end
        ck = self.checkpointer
        t_start = _time.perf_counter()
        t_last = t_start
        self._step_at_run = host.step
        if ck is not None:
            ck.start(host.step)
        if not self._resumed:
            self._record(force=True)
        while True:
            end = self._end
            if host.step >= end:
                # adaptive time step: the steps so far may fall short of the time asked for
                if self.end_time is None or host.time >= self.end_time * (1.0 - 1e-9):
                    break
                end = self._end = host.step + max(1, int(math.ceil((self.end_time - host.time) / float(host.dt))))
            s = host.step
            nxt = min(end, (s // self.check_every + 1) * self.check_every, (s // self.output_every + 1) * self.output_every)
            at_check = self.config is not None and nxt % self.check_every == 0
            at_output = nxt % self.output_every == 0 or nxt == end
            t = _time.perf_counter()
            host.advance(nxt - s, want_details=at_check or at_output)
            self.timings["contact"] += _time.perf_counter() - t
            if at_output:
                self._record(force=nxt == end)
            if at_check:
                t = _time.perf_counter()
                # the new grains appear in the next output row, with their own contacts
                self.check_breakage()
                self.timings["breakage"] += _time.perf_counter() - t
            now = _time.perf_counter()
            if self.progress is not None and (now - t_last >= self.progress_seconds or host.step >= end):
                t_last = now
                self.progress(self._progress_info(end, now - t_start))
            if ck is not None and host.step < end and ck.due(host.step):
                self.write_checkpoint()
                if ck.requested is not None:
                    from .results.checkpoint import RunInterrupted

                    raise RunInterrupted(ck.requested, host.step, ck.path)
        self._complete = True
        if ck is not None:
            self.write_checkpoint()  # the finished state: resume says there is nothing left to do
        return self.events

    # ------------------------------------------------------------------ checkpoints
    def get_state(self):
        """The whole state of the run between two steps, for :func:`idem_yade.results.checkpoint.write_checkpoint`.

        Parts: ``run`` (:attr:`run_info`), ``simulation`` (this loop), ``host`` (the
        host's ``get_state()``: bodies and particles, walls, contact model, time step),
        ``recorder`` (its ``get_state()``, or None), ``random``, ``fines`` and ``parts``.
        """
        host = self.host
        state = {
            "run": dict(self.run_info),
            "simulation": {
                "start_step": int(self._start_step), "end_step": int(self._start_step + self.n_steps),
                "end": int(self._start_step + self.n_steps if self._end is None else self._end),
                "end_time": self.end_time, "complete": bool(self._complete),
                "check_every": self.check_every, "output_every": self.output_every,
                "n_events": self._n_events_before + len(self.events), "unresolved": set(self.unresolved),
                "top_start": self._top_start, "config": self.config,
            },
            "host": host.get_state(),
        }
        state["recorder"] = None if self.recorder is None else self.recorder.get_state()
        state["random"] = {
            "numpy_global": tuple(np.random.get_state()),
            "generators": {k: g.bit_generator.state for k, g in self.rngs.items()},
        }
        fines = self.fines
        state["fines"] = fines.get_state() if hasattr(fines, "get_state") else fines
        state["parts"] = {k: v.get_state() for k, v in self.parts.items()}
        return state

    def write_checkpoint(self):
        """Write :meth:`get_state` with the :attr:`checkpointer`; returns the path."""
        if self.checkpointer is None:
            raise RuntimeError("this Simulation has no checkpointer")
        return self.checkpointer.write(self.get_state(), self.host.step)

    @classmethod
    def from_state(cls, host, state, *, recorder=None, progress=None, progress_seconds=5.0, checkpointer=None):
        """The Simulation of a checkpoint's ``state`` over ``host`` (restored from ``state["host"]``).

        :meth:`run` then continues from the checkpoint's step to the run's end, without
        writing the first row again.
        """
        s = state["simulation"]
        self = cls(host, s["end_step"] - s["start_step"], config=s["config"], check_every=s["check_every"],
                   output_every=s["output_every"], recorder=recorder, progress=progress,
                   progress_seconds=progress_seconds, end_time=s["end_time"], checkpointer=checkpointer,
                   run_info=state.get("run"))
        self._start_step = int(s["start_step"])
        self._end = int(s["end"])
        self._top_start = None if s["top_start"] is None else np.array(s["top_start"], dtype=np.float64)
        self.unresolved = set(s["unresolved"])
        self._n_events_before = int(s["n_events"])
        self._resumed = True
        rnd = state.get("random") or {}
        if rnd.get("numpy_global") is not None:
            np.random.set_state(tuple(rnd["numpy_global"]))
        for name, st in (rnd.get("generators") or {}).items():
            self.rngs[name] = np.random.Generator(getattr(np.random, st["bit_generator"])())
            self.rngs[name].bit_generator.state = st
        if state.get("fines") is not None:
            if hasattr(self.fines, "set_state"):
                self.fines.set_state(state["fines"])
            else:
                self.fines = state["fines"]
        return self

    @property
    def n_events(self):
        """Breakages of the whole run, before a resume included."""
        return self._n_events_before + len(self.events)

    def _progress_info(self, end, elapsed):
        disp = force = float("nan")
        if self._top_start is not None:
            ids, pos, normal, vel, wf = self.host.wall_state()
            k = list(ids).index(self.host.top_wall)
            disp = float(np.dot(pos[k] - self._top_start, normal[k]))  # along its normal, into the box
            force = float(np.dot(-wf[k], normal[k]))
        done = self.host.step - getattr(self, "_step_at_run", self._start_step)
        return {
            "step": self.host.step,
            "n_steps": end,
            "time": self.host.time,
            "top_displacement": disp,
            "top_force": force,
            "grains": len(self.host.particles()),
            "breakages": self.n_events,
            "steps_per_second": done / elapsed if elapsed > 0 else float("nan"),
            "eta": (end - self.host.step) * elapsed / done if done > 0 else float("nan"),
        }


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


def run_params(setup, engine):
    """The parameters a run records (HDF5 attributes, plot captions): the setup's and the engine."""
    params = setup.to_dict()
    params.update(engine=engine, sigma_B=setup.strength, loading_rate=setup.top_velocity)
    if hasattr(setup, "box"):
        params["domain"] = [[0.0, 0.0, 0.0], list(setup.box)]
    return params


def _setup_fields(setup):
    return {f.name: getattr(setup, f.name) for f in dataclasses.fields(setup) if f.name != "name"}


def _checkpointer(checkpoint_every, checkpoint_seconds, on_checkpoint):
    from .results.checkpoint import Checkpointer

    # the path is set once the Recorder has chosen the folder it writes into
    return Checkpointer(Path("checkpoint.h5"), every_steps=checkpoint_every, every_seconds=checkpoint_seconds,
                        on_write=on_checkpoint)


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
                   **engine_kwargs):
    """Run an experiment setup with the standalone engine; write ``out_dir``; return the Simulation.

    Every parameter and input is checked first — the step count, the breakage
    configuration, the memory the grains will need, the output folder, the grains
    (built and checked for overlaps) and the time step — and only then is ``out_dir``
    touched. An ``overwrite`` of an earlier run writes beside it and replaces it when the
    run is complete (``keep_partial``: also when it stops early; see
    :class:`~idem_yade.results.output.Recorder`).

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
    on_checkpoint : callable(step, path) or None
        Called after each checkpoint.
    **engine_kwargs
        For :class:`~idem_yade.mechanics.integrator.Engine` (``allow_large_dt``,
        ``allow_overlap``, ``params``, ...).
    """
    from .results.output import CHECKPOINT_NAME, Recorder, check_output_dir

    # 1. every check that needs no grain
    n = setup.n_steps if n_steps is None else check_steps(n_steps, "n_steps")
    config = breakage_config(setup) if setup.breakage else None
    progress_fn = _progress_fn(progress)
    ck = _checkpointer(checkpoint_every, checkpoint_seconds, on_checkpoint)
    setup.check_memory()
    check_output_dir(out_dir, overwrite)
    # 2. the grains, the engine (overlaps, time step) and the loop
    scene = setup.build()
    host = StandaloneHost(scene, **engine_kwargs)
    run_info = dict(experiment=setup.name, setup=_setup_fields(setup), engine="standalone", out_dir=str(out_dir),
                    n_steps=n, vtk=bool(vtk), checkpoint_every=checkpoint_every,
                    checkpoint_seconds=checkpoint_seconds, keep_partial=bool(keep_partial),
                    engine_options=dict(engine_kwargs))
    # a full run goes on until the top wall has travelled its target (the adaptive step may be smaller than dt)
    end_time = setup.target_displacement / setup.top_velocity if n_steps is None else None
    sim = Simulation(host, n, config=config, check_every=setup.check_every, output_every=setup.output_every,
                     progress=progress_fn, progress_seconds=progress_seconds, end_time=end_time, checkpointer=ck,
                     run_info=run_info)
    # 3. only now the output folder
    rec = Recorder(out_dir, params=run_params(setup, "standalone"), overwrite=overwrite, keep_partial=keep_partial,
                   h5_every=setup.output_every, vtk_every=setup.vtk_every if vtk else None)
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
    from .results.checkpoint import find_checkpoint, read_checkpoint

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
    from .results.checkpoint import Checkpointer
    from .results.output import CHECKPOINT_NAME, Recorder

    state, folder = read_resume_state(out_dir)
    run_info = state["run"]
    if run_info.get("engine") != "standalone":
        raise ValueError(f"the run in {out_dir} ran in {run_info.get('engine')!r}; resume it with idem_yade.resume")
    keep = bool(run_info.get("keep_partial", False)) if keep_partial is None else bool(keep_partial)
    progress_fn = _progress_fn(progress)
    host = StandaloneHost.from_state(state["host"])
    ck = Checkpointer(Path(folder) / CHECKPOINT_NAME, every_steps=run_info.get("checkpoint_every"),
                      every_seconds=run_info.get("checkpoint_seconds"), on_write=on_checkpoint)
    rec = Recorder.resume(folder, state["recorder"], target=out_dir, keep_partial=keep)
    sim = Simulation.from_state(host, state, recorder=rec, progress=progress_fn, progress_seconds=progress_seconds,
                                checkpointer=ck)
    log.info("resuming %s at step %d of %d", out_dir, host.step, sim._end)
    with rec:
        sim.run()
    return sim


#: The YADE script of each experiment, in ``yade_scripts/``.
YADE_SCRIPTS = {"three_particle": "three_particle.py", "single_sphere": "single_sphere.py"}


def run_yade(setup, out_dir, *, overwrite=False, n_steps=None, extra=(), keep_partial=False, allow_large_dt=False,
             checkpoint_every=None, checkpoint_seconds=None):
    """Run an experiment setup in YADE (``yade -n -x yade_scripts/<experiment>.py``); return its exit code.

    Every parameter of ``setup`` that differs from its class's default is passed as
    ``--name=value``, as are the run options given here (``n_steps`` as ``--steps``: 0
    runs no step, as in the standalone engine); ``extra`` adds more script arguments.
    The script checks them all before it touches ``out_dir``. Raises
    FileNotFoundError when the ``yade`` executable is not on PATH.
    """
    yade, script = _yade_script(setup.name)
    cmd = [yade, "-n", "-x", str(script), f"--out={out_dir}"]
    for flag, on in (("overwrite", overwrite), ("keep_partial", keep_partial), ("allow_large_dt", allow_large_dt)):
        if on:
            cmd.append(f"--{flag}=1")
    if n_steps is not None:
        cmd.append(f"--steps={check_steps(n_steps, 'n_steps')}")
    for name, value in (("checkpoint_every", checkpoint_every), ("checkpoint_seconds", checkpoint_seconds)):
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
    import subprocess

    print("running:", " ".join(cmd), flush=True)
    proc = subprocess.Popen(cmd)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        # Ctrl-C reaches YADE too (same process group): it checkpoints and exits 130
        return proc.wait()


def _yade_script(experiment):
    import shutil

    yade = shutil.which("yade")
    if yade is None:
        raise FileNotFoundError("the 'yade' executable is not on PATH (apt-get install yade, or bash tools/setup.sh)")
    return yade, Path(__file__).resolve().parents[1] / "yade_scripts" / YADE_SCRIPTS[experiment]


def resume(out_dir, *, progress=True, keep_partial=None):
    """Continue the run of ``out_dir`` from its last checkpoint, in the engine it ran in.

    Standalone: returns the :class:`Simulation` (:func:`resume_standalone`); YADE: runs
    the experiment's script with ``resume=1`` and returns its exit code.
    """
    state, _ = read_resume_state(out_dir)
    engine = state["run"].get("engine")
    if engine == "standalone":
        return resume_standalone(out_dir, progress=progress, keep_partial=keep_partial)
    if engine == "yade":
        yade, script = _yade_script(state["run"]["experiment"])
        shape = (state["run"].get("engine_options") or {}).get("shape", "levelset")
        cmd = [yade, "-n", "-x", str(script), f"--out={out_dir}", "--resume=1", f"--shape={shape}"]
        if keep_partial is not None:
            cmd.append(f"--keep_partial={int(bool(keep_partial))}")
        return _call_yade(cmd)
    raise ValueError(f"the checkpoint of {out_dir} names an unknown engine {engine!r}")


def run(setup, out_dir, *, engine="standalone", overwrite=False, n_steps=None, progress=True, **options):
    """Run an experiment setup and write ``out_dir`` (``timeseries.h5``, ``vtk/``); the one front door.

    Parameters
    ----------
    setup : ThreeParticleSetup or SingleSphereSetup
        The experiment (:mod:`idem_yade.experiments`).
    out_dir : str or Path
        The output folder; it must not exist unless ``overwrite``.
    engine : {"standalone", "yade"}
        ``"standalone"`` runs here and returns the :class:`Simulation`; ``"yade"`` runs
        the experiment's script in the ``yade`` executable and returns its exit code.
    n_steps : int or None
        Stop after this many steps (a short run; 0 runs none); None: the setup's full run.
    **options
        ``keep_partial``, ``checkpoint_every``, ``checkpoint_seconds`` (both engines),
        ``allow_large_dt`` (both), and the engine's own (:func:`run_standalone`,
        :func:`run_yade`).
    """
    if engine == "standalone":
        return run_standalone(setup, out_dir, overwrite=overwrite, progress=progress, n_steps=n_steps, **options)
    if engine == "yade":
        return run_yade(setup, out_dir, overwrite=overwrite, n_steps=n_steps, **options)
    raise ValueError(f"engine must be 'standalone' or 'yade', got {engine!r}")
