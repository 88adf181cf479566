"""Algorithm 1 around any host: step, check breakage, replace broken grains, record (DESIGN.md §5–7).

Contract: :class:`Simulation` drives a *host* — the standalone engine
(:class:`~idem_yade.hosts.standalone.StandaloneHost`) or YADE (:class:`idem_yade.hosts.yade_host.YadeSimHost`) — through
one loop that is the same for both: advance to the next check or output step, record a
snapshot, check every grain in contact against its strength and replace the broken ones
by their fragments (carrying strength, parent and generation forward), and report
progress. A host implements the small :class:`~idem_yade.hosts.base.Host` protocol; everything else here is
shared, so the two engines break grains and write outputs identically.
"""

from __future__ import annotations

import logging
import math
import sys
import time as _time
from dataclasses import dataclass

import numpy as np

from .breakage import breaker as _bk
from .hosts.standalone import StandaloneHost
from .mechanics.contact import spot_link_distance
from .particles.frames import matrix_to_quat, quat_to_matrix

__all__ = [
    "BreakEvent",
    "Simulation",
    "breakage_config",
    "print_progress",
    "run",
    "run_params",
    "run_standalone",
    "run_yade",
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
    """

    def __init__(self, host, n_steps, *, config=None, check_every=200, output_every=1000,
                 recorder=None, progress=None, progress_seconds=5.0, end_time=None):
        if int(n_steps) < 0:
            raise ValueError(f"n_steps must be >= 0, got {n_steps!r}")
        for name, v in (("check_every", check_every), ("output_every", output_every)):
            if int(v) < 1:
                raise ValueError(f"{name} must be >= 1 step, got {v!r}")
        self.host = host
        self.n_steps = int(n_steps)
        self.end_time = None if end_time is None else float(end_time)
        self.config = config
        self.check_every = int(check_every)
        self.output_every = int(output_every)
        self.recorder = recorder
        self.progress = progress
        self.progress_seconds = float(progress_seconds)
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
        """Run to ``n_steps``; returns the list of :class:`BreakEvent`. Outputs are flushed as it goes."""
        host = self.host
        end = self._start_step + self.n_steps
        t_start = _time.perf_counter()
        t_last = t_start
        self._record(force=True)
        while True:
            if host.step >= end:
                # adaptive time step: the steps so far may fall short of the time asked for
                if self.end_time is None or host.time >= self.end_time * (1.0 - 1e-9):
                    break
                end = host.step + max(1, int(math.ceil((self.end_time - host.time) / float(host.dt))))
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
        return self.events

    def _progress_info(self, end, elapsed):
        disp = force = float("nan")
        if self._top_start is not None:
            ids, pos, normal, vel, wf = self.host.wall_state()
            k = list(ids).index(self.host.top_wall)
            disp = float(np.dot(pos[k] - self._top_start, normal[k]))  # along its normal, into the box
            force = float(np.dot(-wf[k], normal[k]))
        done = self.host.step - self._start_step
        return {
            "step": self.host.step,
            "n_steps": end,
            "time": self.host.time,
            "top_displacement": disp,
            "top_force": force,
            "grains": len(self.host.particles()),
            "breakages": len(self.events),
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


def run_standalone(setup, out_dir, *, overwrite=False, progress=True, n_steps=None, vtk=True, **engine_kwargs):
    """Run an experiment setup with the standalone engine; write ``out_dir``; return the Simulation.

    ``n_steps`` overrides the setup's (a short run).
    """
    from .results.output import Recorder

    scene = setup.build()
    host = StandaloneHost(scene, **engine_kwargs)
    params = run_params(setup, "standalone")
    n = setup.n_steps if n_steps is None else int(n_steps)
    # a full run goes on until the top wall has travelled its target (the adaptive step may be smaller than dt)
    end_time = setup.target_displacement / setup.top_velocity if n_steps is None else None
    with Recorder(out_dir, params=params, overwrite=overwrite, h5_every=setup.output_every,
                  vtk_every=setup.vtk_every if vtk else None) as rec:
        sim = Simulation(
            host, n, config=breakage_config(setup) if setup.breakage else None,
            check_every=setup.check_every, output_every=setup.output_every, recorder=rec,
            progress=print_progress if progress else None, end_time=end_time,
        )
        sim.run()
    return sim


#: The YADE script of each experiment, in ``yade_scripts/``.
YADE_SCRIPTS = {"three_particle": "three_particle.py", "single_sphere": "single_sphere.py"}


def run_yade(setup, out_dir, *, overwrite=False, n_steps=None, extra=()):
    """Run an experiment setup in YADE (``yade -n -x yade_scripts/<experiment>.py``); return its exit code.

    Every parameter of ``setup`` that differs from its class's default is passed as
    ``--name value``; ``extra`` adds more script arguments. Raises FileNotFoundError when
    the ``yade`` executable is not on PATH.
    """
    import dataclasses
    import shutil
    import subprocess
    from pathlib import Path

    yade = shutil.which("yade")
    if yade is None:
        raise FileNotFoundError("the 'yade' executable is not on PATH (apt-get install yade, or bash tools/setup.sh)")
    script = Path(__file__).resolve().parents[1] / "yade_scripts" / YADE_SCRIPTS[setup.name]
    cmd = [yade, "-n", "-x", str(script), "--out", str(out_dir)]
    if overwrite:
        cmd.append("--overwrite")
    if n_steps is not None:
        cmd += ["--steps", str(int(n_steps))]
    for f in dataclasses.fields(setup):
        value = getattr(setup, f.name)
        if f.name == "name" or value == f.default:
            continue
        text = " ".join(repr(float(v)) for v in value) if isinstance(value, tuple) else str(value)
        cmd += [f"--{f.name}={text}"]
    cmd += [str(a) for a in extra]
    print("running:", " ".join(cmd), flush=True)
    return subprocess.call(cmd)


def run(setup, out_dir, *, engine="standalone", overwrite=False, n_steps=None, progress=True):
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
        Stop after this many steps (a short run); None: the setup's full run.
    """
    if engine == "standalone":
        return run_standalone(setup, out_dir, overwrite=overwrite, progress=progress, n_steps=n_steps)
    if engine == "yade":
        return run_yade(setup, out_dir, overwrite=overwrite, n_steps=n_steps)
    raise ValueError(f"engine must be 'standalone' or 'yade', got {engine!r}")
