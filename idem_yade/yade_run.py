"""The YADE scripts' driver: parameters from ``name=value`` arguments and ``yade-batch`` tables, then Algorithm 1 in YADE.

Contract: imported only inside the ``yade`` executable (it imports ``yade``, as
:mod:`idem_yade.hosts.yade_host` does). :func:`script_params` turns a script's command
line (and a ``yade-batch`` table line) into an experiment setup and script options;
:func:`run_script` builds the scene, copies it into YADE
(:class:`~idem_yade.hosts.yade_host.YadeSimHost`) and runs
:class:`idem_yade.simulation.Simulation`, with outputs, progress lines and, with the
GUI, YADE's 3D view. This is what every script in ``yade_scripts/`` calls.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np

import yade

from . import simulation as _sim
from .hosts.yade_host import O, YadeSimHost
from .mechanics.contact import ContactParams
from .particles.frames import quat_to_matrix

__all__ = ["script_params", "run_script", "SCRIPT_OPTIONS"]

log = logging.getLogger(__name__)

#: Options of the scripts in yade_scripts/ besides the experiment's own parameters
#: (name: (default, meaning)); all can be given as ``name=value`` arguments or as columns
#: of a ``yade-batch`` table.
SCRIPT_OPTIONS = {
    "out": ("out/{experiment}", "output directory (timeseries.h5, vtk/, plots/); empty: no outputs"),
    "overwrite": (False, "replace an existing output directory"),
    "max_steps": (0, "stop after this many steps (0: at the target displacement); alias steps"),
    "shape": ("levelset", "grain shapes in YADE: 'levelset' (3D view) or 'none'"),
    "progress_seconds": (5.0, "seconds of wall time between progress lines"),
    "summary": ("", "JSON file of rows (step, time, wall displacement and forces, kinetic energy, extents)"),
    "summary_every": (100, "steps between summary rows"),
}


#: Other names of script options (the ``idem-yade run --engine yade`` command passes ``--steps``).
_ALIASES = {"steps": "max_steps"}


def _parse_args(argv, experiment, defaults):
    """``name=value``, ``--name value``, ``--name=value`` and bare ``--flag`` (true) pairs; ``--help`` prints them."""
    argv = [str(a) for a in argv]
    out = []
    k = 0
    while k < len(argv):
        arg = argv[k]
        k += 1
        if arg in ("-h", "--help", "help"):
            print(_usage(experiment, defaults))
            raise SystemExit(0)
        flag = arg.startswith("--")
        key, sep, value = arg.lstrip("-").partition("=")
        key = key.strip().replace("-", "_")
        key = _ALIASES.get(key, key)
        if not sep:
            if not flag:
                raise ValueError(f"arguments are name=value or --name value, got {arg!r}")
            if k < len(argv) and not argv[k].startswith("--"):
                value = argv[k]
                k += 1
            else:
                value = "true"
        if key not in defaults:
            raise ValueError(f"unknown parameter {key!r} for {experiment}; known: {', '.join(sorted(defaults))}")
        out.append((key, value))
    return out


def _usage(experiment, defaults):
    lines = [f"parameters of {experiment} (name=value or --name value; also columns of a yade-batch table):"]
    for key in defaults:
        meaning = SCRIPT_OPTIONS[key][1] if key in SCRIPT_OPTIONS else "see idem_yade.experiments.setups"
        lines.append(f"  {key:<22} {defaults[key]!r:<14} {meaning}")
    return "\n".join(lines)


def script_params(experiment, argv=()):
    """The experiment setup and script options of a ``yade`` script run.

    Precedence: the defaults of the experiment (:mod:`idem_yade.experiments.setups`) and of
    :data:`SCRIPT_OPTIONS` < a ``yade-batch`` table line (``utils.readParamsFromTable``,
    which also records them in ``O.tags``) < arguments in ``argv`` (``name=value``,
    ``--name value``, ``--name=value``, a bare ``--flag`` meaning true; ``--help`` prints
    the list and exits).

    Returns ``(setup, options)``; ValueError names an unknown parameter and lists the
    known ones.
    """
    import dataclasses

    from .experiments.setups import _SETUPS, convert_param, setup_from_dict

    try:
        cls = _SETUPS[experiment]
    except KeyError:
        raise ValueError(f"unknown experiment {experiment!r}; known: {sorted(_SETUPS)}") from None
    fields = {f.name: f.default for f in dataclasses.fields(cls) if f.name != "name"}
    defaults = dict(fields)
    defaults.update({k: v[0] for k, v in SCRIPT_OPTIONS.items()})
    yade.utils.readParamsFromTable(noTableOk=True, **defaults)
    from yade.params import table

    values = {k: getattr(table, k) for k in defaults}
    for key, value in _parse_args(argv, experiment, defaults):
        values[key] = value
    setup = setup_from_dict(experiment, {k: values[k] for k in fields})
    options = {k: convert_param(k, values[k], SCRIPT_OPTIONS[k][0]) for k in SCRIPT_OPTIONS}
    if options["shape"] not in ("levelset", "none"):
        raise ValueError(f"shape must be 'levelset' or 'none', got {options['shape']!r}")
    return setup, options


class _Summary:
    """Rows of a script's JSON summary, taken by a host hook every ``every`` steps.

    A second hook, every step, sums the work the top wall does on the grains
    (``-F_wall · v_wall dt``), the energy the kinetic energy must stay below.
    """

    def __init__(self, sim_host, every):
        self.sim_host = sim_host
        self.rows = []
        self.work = 0.0
        host = sim_host.host
        self._top_row = host.wall_ids.index(sim_host.top_wall)
        self._top_vel = np.array(O.bodies[sim_host.top_wall].state.vel.__getinitargs__())
        host.add_hook(self._work, every=1, details=False)
        host.add_hook(self._row, every=every, details=False)
        self._row(host, None)

    def _work(self, host, result):
        if result is not None:
            self.work -= float(result.wall_force[self._top_row] @ self._top_vel) * O.dt

    def _row(self, host, result):
        ids, pos, normal, vel, force = self.sim_host.wall_state()
        top = ids.index(self.sim_host.top_wall)
        bottom = ids.index(self.sim_host.bottom_wall)
        gpos, gquat, gvel, gangvel = host.states()
        lo, hi, depth = [], [], 0.0
        for k, i in enumerate(host.ids):
            nodes = gpos[k] + host.particles[i].nodes @ quat_to_matrix(gquat[k]).T
            lo.append(nodes.min(axis=0).tolist())
            hi.append(nodes.max(axis=0).tolist())
            behind = -((nodes[:, None, :] - pos[None, :, :]) * normal[None, :, :]).sum(axis=2)
            depth = max(depth, float(behind.max()))
        self.rows.append(dict(
            step=O.iter, time=O.time,
            top_displacement=self.sim_host.top_displacement(),
            top_force=float(np.dot(-force[top], normal[top])),
            bottom_force=float(np.dot(-force[bottom], normal[bottom])),
            kinetic_energy=host.kinetic_energy(), top_work=self.work,
            grains=len(host.ids), centroid=gpos.tolist(), nodes_min=lo, nodes_max=hi,
            wall_pos=pos.tolist(), max_wall_penetration=depth,
            finite=bool(np.all(np.isfinite(gpos)) and np.all(np.isfinite(gvel)) and np.all(np.isfinite(gangvel))),
        ))


def _gui():
    """True when yade runs with its GUI (``yade script.py`` on a display, not ``-n``)."""
    try:
        import yade.runtime as rt

        return (not rt.opts.nogui) and bool(rt.hasDisplay)
    except (ImportError, AttributeError):
        return False


def run_script(experiment, argv=()):
    """Run one of the paper's experiments in YADE, as the scripts in yade_scripts/ do.

    Reads the parameters (:func:`script_params`), builds the scene
    (:mod:`idem_yade.experiments.setups`), copies it into YADE (:class:`YadeSimHost`) and runs
    :class:`idem_yade.simulation.Simulation` to the target displacement (or
    ``max_steps``), with breakage if the setup's ``breakage`` is on, printing progress
    lines (step, time, top-wall displacement and force, grains, steps/s). Returns the
    Simulation. With YADE's GUI (``yade script.py`` on a display) the run goes on in a
    thread and the 3D view opens; otherwise (``yade -n -x``, ``yade-batch``) this returns
    when the run is done.
    """
    setup, opt = script_params(experiment, argv)
    opt["out"] = str(opt["out"] or "").format(experiment=experiment)
    t0 = time.perf_counter()
    scene = setup.build()
    params = ContactParams.from_material(scene.material, mu_wall=getattr(setup, "walls_mu", None))
    sim_host = YadeSimHost(scene, params=params, shape=opt["shape"])
    t_build = time.perf_counter() - t0
    n_steps = setup.n_steps if opt["max_steps"] <= 0 else min(setup.n_steps, opt["max_steps"])
    print(f"[idem_yade] {experiment}: {len(scene.bodies)} grains, {len(scene.walls)} walls, dt = {setup.dt:.3g} s, "
          f"top wall {setup.top_velocity:g} m/s, {n_steps:,} steps to "
          f"{n_steps * setup.dt * setup.top_velocity * 1e3:.4g} mm; breakage {'on' if setup.breakage else 'off'}; "
          f"scene built in {t_build:.1f} s", flush=True)
    summary = _Summary(sim_host, opt["summary_every"]) if opt["summary"] else None
    config = _sim.breakage_config(setup) if setup.breakage else None
    recorder = None
    if opt["out"]:
        from .results.output import Recorder

        p = _sim.run_params(setup, "yade")
        recorder = Recorder(opt["out"], params=p, overwrite=opt["overwrite"], h5_every=setup.output_every,
                            vtk_every=setup.vtk_every)

    def progress(info):
        _sim.print_progress(dict(info, top_displacement=sim_host.top_displacement()))

    # a full run goes on until the top wall has travelled its target (the adaptive step may be smaller than dt)
    end_time = setup.target_displacement / setup.top_velocity if opt["max_steps"] <= 0 else None
    sim = _sim.Simulation(sim_host, n_steps, config=config, check_every=setup.check_every,
                          output_every=setup.output_every, recorder=recorder,
                          progress=progress, progress_seconds=opt["progress_seconds"], end_time=end_time)

    def finish():
        t1 = time.perf_counter()
        try:
            sim.run()
        finally:
            if recorder is not None:
                recorder.close()
        wall = time.perf_counter() - t1
        print(f"[idem_yade] done: {O.iter:,} steps in {wall:.1f} s ({O.iter / max(wall, 1e-9):,.0f} steps/s), "
              f"{len(sim.events)} breakages, {len(sim_host.host.ids)} grains", flush=True)
        t = sim.timings
        print(f"[idem_yade] time split: contact+integration {t['contact']:.2f} s, breakage {t['breakage']:.2f} s, "
              f"output {t['output']:.2f} s", flush=True)
        if opt["out"]:
            from .results.plots import plot_all

            paths = plot_all(opt["out"])
            print(f"[idem_yade] {len(paths)} figures in {os.path.join(opt['out'], 'plots')}", flush=True)
        if summary is not None:
            import json

            with open(opt["summary"], "w") as fh:
                json.dump(dict(experiment=experiment, params=setup.to_dict(), n_steps=n_steps, rows=summary.rows,
                               box=list(getattr(setup, "box", ())), events=len(sim.events), seconds=wall),
                          fh, indent=1)

    if _gui():
        # with the 3D view: run in a thread, so the view and YADE's prompt stay live
        import threading

        try:
            import yade.qt

            yade.qt.View()
        except Exception as exc:  # the view is a convenience; the run goes on without it
            log.warning("could not open YADE's 3D view: %s", exc)
        threading.Thread(target=finish, name="idem_yade run", daemon=True).start()
    else:
        finish()
    return sim
