"""The YADE scripts' driver: parameters from ``name=value`` arguments and ``yade-batch`` tables, then Algorithm 1 in YADE.

Contract: imported only inside the ``yade`` executable (it imports ``yade``, as
:mod:`idem_yade.hosts.yade_host` does). :func:`script_params` turns a script's command
line (and a ``yade-batch`` table line) into an experiment setup and script options;
:func:`run_script` builds the scene, copies it into YADE
(:class:`~idem_yade.hosts.yade_host.YadeSimHost`) and runs
:class:`idem_yade.runner.loop.Simulation`, with outputs, progress lines and, with the
GUI, YADE's 3D view. This is what every script in ``yade_scripts/`` calls.

As in the standalone engine, every parameter and option is checked, the grains built
and checked (overlaps, time step) before the output folder is touched; an overwrite is
written beside the old run and replaces it when complete; checkpoints are written every
``checkpoint_every`` steps / ``checkpoint_seconds`` and at SIGINT or SIGTERM (then the
script exits with 130 or 143), and ``resume=1`` continues the run of ``out`` from its
last checkpoint, appending to the same ``timeseries.h5``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import sys
import time

import numpy as np

import yade

from . import assembly as _run
from . import loop as _loop
from ..hosts.yade_host import O, YadeSimHost
from ..mechanics.contact import ContactParams
from ..particles.frames import quat_to_matrix

__all__ = ["main", "script_params", "run_script", "open_view", "hide_facing_walls", "save_view", "SCRIPT_OPTIONS",
           "VIEW_DIRECTIONS"]

log = logging.getLogger(__name__)

#: Options of the scripts in yade_scripts/ besides the experiment's own parameters
#: (name: (default, "unit: meaning")); all can be given as ``name=value`` arguments or as columns
#: of a ``yade-batch`` table.
SCRIPT_OPTIONS = {
    "out": ("out/{experiment}", "path: output directory (timeseries.h5, vtk/, plots/); empty: no outputs"),
    "overwrite": (False, "—: replace an existing output directory (once the new run is complete)"),
    "keep_partial": (False, "—: with overwrite: replace the old run also when the new one stops early"),
    "resume": (False, "—: continue the run in out from its last checkpoint"),
    "max_steps": (None, "steps: to run (none: to the target displacement; 0: none); alias steps"),
    "checkpoint_every": (None, "steps: between checkpoints (none: by time only)"),
    "checkpoint_seconds": (600.0, "s: wall-clock time between checkpoints (none: by steps only)"),
    "checkpoint_interval": (None, "s: simulated time between checkpoints (none: not by simulated time)"),
    "allow_large_dt": (False, "—: run even if dt is above the critical time step"),
    "allow_overlap": (False, "—: start even if grains overlap each other or the walls"),
    "allow_fast_wall": (False, "—: run even if the top wall moves more than 0.05 of the smallest grain in one step"),
    "shape": ("levelset", "—: grain shapes in YADE: levelset (3D view) or none"),
    "motion": ("newton", "—: who moves the grains: newton (YADE's NewtonIntegrator) or engine (our integrator, "
                         "the states written into YADE: faster for big packs)"),
    "mirror_every": (1, "steps: with motion=engine, between writes of the states into YADE's bodies"),
    "progress_seconds": (5.0, "s: wall time between progress lines"),
    "summary": ("", "path: JSON file of rows (step, time, wall displacement and forces, kinetic energy, extents)"),
    "summary_every": (100, "steps: between summary rows"),
    "view": ("xz", "—: YADE's 3D view: xz (side view along +y, Fig. 14), yz (along -x, Fig. 13) or free"),
    "snapshot": ("", "path: with the GUI, save the 3D view as this image file at the end of the run"),
    "plots": (True, "—: write the figures into out/plots/ at the end of the run"),
}

#: Types of the options whose default does not say it (None defaults).
_OPTION_KINDS = {"max_steps": "int", "checkpoint_every": "int", "checkpoint_seconds": "float",
                 "checkpoint_interval": "float"}

#: Camera of the 3D view per ``view`` option: (view direction, up vector).
VIEW_DIRECTIONS = {"xz": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), "yz": ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0))}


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
    """The ``--help`` text: every parameter and option with its default, unit and meaning.

    The experiment's parameters are documented by its set-up dataclass's field comments
    (:func:`idem_yade.experiments.params.field_docs`), the options by :data:`SCRIPT_OPTIONS`.
    """
    from ..experiments.params import field_docs, format_default, format_rows, split_doc
    from ..experiments.setups import _SETUPS

    docs = {k: (d.unit, d.meaning) for k, d in field_docs(_SETUPS[experiment]).items()}
    docs.update({k: split_doc(v[1]) for k, v in SCRIPT_OPTIONS.items()})
    rows = [(key, format_default(defaults[key]), *docs.get(key, ("", ""))) for key in defaults]
    head = (f"parameters of {experiment} (name=value or --name value; also columns of a yade-batch table; "
            "SI units, '—' dimensionless):")
    return "\n".join([head] + format_rows(rows))


def script_params(experiment, argv=()):
    """The experiment setup and script options of a ``yade`` script run.

    Precedence: the defaults of the experiment (:mod:`idem_yade.experiments.setups`) and of
    :data:`SCRIPT_OPTIONS` < a ``yade-batch`` table line (``utils.readParamsFromTable``,
    which also records them in ``O.tags``) < arguments in ``argv`` (``name=value``,
    ``--name value``, ``--name=value``, a bare ``--flag`` meaning true; ``--help`` prints
    the list and exits).

    Returns ``(setup, options)``; ValueError names an unknown parameter and lists the
    known ones. With ``resume=1`` the setup is None (the run's own comes from its
    checkpoint) and ``options["setup_given"]`` holds the set-up parameters given.
    """
    import dataclasses

    from ..experiments.setups import _SETUPS, convert_param, setup_from_dict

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
    options = _check_options({k: convert_param(k, values[k], SCRIPT_OPTIONS[k][0], kind=_OPTION_KINDS.get(k))
                              for k in SCRIPT_OPTIONS})
    if options["resume"]:
        # the run goes on with its own set-up, from its checkpoint (one that needs an input file, as
        # plates' grain_image, has no default to build): only what is given here is checked against it
        options["setup_given"] = {k: values[k] for k in fields if values[k] is not fields[k] and values[k] != fields[k]}
        return None, options
    return setup_from_dict(experiment, {k: values[k] for k in fields}), options


def _check_options(o):
    """Every script option checked (ValueError naming it and its value)."""
    from ..experiments.setups import _check_bool, _check_int

    for name in ("overwrite", "keep_partial", "resume", "allow_large_dt", "allow_overlap", "allow_fast_wall", "plots"):
        o[name] = _check_bool(name, o[name])
    if o["max_steps"] is not None:
        o["max_steps"] = _loop.check_steps(o["max_steps"], "max_steps")
    if o["checkpoint_every"] is not None:
        o["checkpoint_every"] = _check_int("checkpoint_every", o["checkpoint_every"], 1)
    o["summary_every"] = _check_int("summary_every", o["summary_every"], 1)
    v = o["checkpoint_seconds"]
    if v is not None:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"checkpoint_seconds must be a finite time > 0 s (or none), got {v!r}")
        o["checkpoint_seconds"] = float(v)
    v = o["progress_seconds"]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"progress_seconds must be a finite time >= 0 s, got {v!r}")
    o["progress_seconds"] = float(v)
    if o["shape"] not in ("levelset", "none"):
        raise ValueError(f"shape must be 'levelset' or 'none', got {o['shape']!r}")
    if o["motion"] not in ("newton", "engine"):
        raise ValueError(f"motion must be 'newton' or 'engine', got {o['motion']!r}")
    o["mirror_every"] = _check_int("mirror_every", o["mirror_every"], 1)
    if o["mirror_every"] > 1 and o["motion"] != "engine":
        raise ValueError(f"mirror_every={o['mirror_every']} needs motion=engine")
    if o["view"] not in (*VIEW_DIRECTIONS, "free"):
        raise ValueError(f"view must be one of {[*VIEW_DIRECTIONS, 'free']}, got {o['view']!r}")
    for name in ("out", "summary", "snapshot"):
        if not isinstance(o[name], str):
            raise ValueError(f"{name} must be a path, got {o[name]!r}")
    if o["resume"] and not o["out"]:
        raise ValueError("resume=1 needs the output directory of the run to continue (out=...)")
    return o


class _Summary:
    """Rows of a script's JSON summary, taken by a host hook every ``every`` steps.

    A second hook, every step, sums the work the top wall does on the grains
    (``-F_wall · v_wall dt``), the energy the kinetic energy must stay below. Its
    rows and work go into the run's checkpoints (:meth:`get_state`).
    """

    def __init__(self, sim_host, every, *, first_row=True):
        self.sim_host = sim_host
        self.rows = []
        self.work = 0.0
        host = sim_host.host
        self._top_row = host.wall_ids.index(sim_host.top_wall)
        self._top_vel = np.array(O.bodies[sim_host.top_wall].state.vel.__getinitargs__())
        host.add_hook(self._work, every=1, details=False)
        host.add_hook(self._row, every=every, details=False)
        if first_row:
            self._row(host, None)

    def get_state(self):
        return {"rows": json.dumps(self.rows), "work": self.work}

    def set_state(self, state):
        self.rows = json.loads(state["rows"])
        self.work = float(state["work"])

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
            step=self.sim_host.step, time=self.sim_host.time,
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


def _scene_box(scene, setup):
    """(lo, hi) world box of the experiment, m: the setup's ``box`` if it has one, else the grains' extent."""
    box = getattr(setup, "box", None)
    if box is not None:
        return np.zeros(3), np.asarray(box, dtype=np.float64)
    lo = np.min([b.pos - b.particle.bounding_radius for b in scene.bodies.values()], axis=0)
    hi = np.max([b.pos + b.particle.bounding_radius for b in scene.bodies.values()], axis=0)
    pad = 0.1 * float(np.max(hi - lo))
    return lo - pad, hi + pad


def open_view(which, box, walls=None):
    """Open YADE's 3D view looking at ``box`` ((lo, hi), m) from a side (``which`` in :data:`VIEW_DIRECTIONS`).

    ``"xz"``: along +y, x to the right, z up (the paper's Fig. 14); ``"yz"``: along
    -x, y to the right (Fig. 13); ``"free"``: YADE's own default camera. Orthographic,
    fitted to the box. ``walls`` ({YADE id: unit normal}): the walls that face the
    camera are hidden (:func:`hide_facing_walls`). Returns the view.
    """
    import yade.qt

    view = yade.qt.View()
    if which != "free":
        direction, up = VIEW_DIRECTIONS[which]
        view.viewDir = direction
        view.upVector = up
        view.ortho = True
        lo, hi = (np.asarray(b, dtype=np.float64) for b in box)
        pad = 0.04 * (hi - lo)
        view.fitAABB(tuple((lo - pad).tolist()), tuple((hi + pad).tolist()))
        hide_facing_walls(walls, direction)
    return view


def hide_facing_walls(walls, direction):
    """Hide, in the 3D view, the walls whose normal is along the view ``direction``.

    YADE draws a wall as a grid of lines across the scene, which would cover the grains;
    the walls seen edge-on (the plates in a side view) stay, as lines. YADE's renderer
    forgets hidden bodies when ``O.bodies`` changes (a breakage), so this is called
    again after each output step.
    """
    import yade.qt

    renderer = yade.qt.Renderer()
    for wid, normal in (walls or {}).items():
        if abs(float(np.dot(normal, direction))) > 0.9:
            renderer.hideBody(int(wid))


def save_view(view, path, *, timeout=30.0):
    """Save the 3D view to ``path`` (format from its extension) and return True once written.

    YADE's ``GLViewer.saveSnapshot`` only asks for the next frame to be saved (as JPEG,
    whatever the name); this waits for it and converts it (Pillow).
    """
    from PIL import Image

    path = os.path.abspath(path)
    raw = path + ".snapshot"
    if os.path.exists(raw):
        os.unlink(raw)
    view.saveSnapshot(raw)
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if os.path.exists(raw) and os.path.getsize(raw) > 0:
            time.sleep(0.3)  # let the writer finish
            with Image.open(raw) as im:
                im.convert("RGB").save(path)
            os.unlink(raw)
            return True
        time.sleep(0.1)
    log.warning("the 3D view was not saved to %s within %.0f s", path, timeout)
    return False


def main(experiment, argv=()):
    """What the scripts in ``yade_scripts/`` call: :func:`run_script`, an error reported in one line.

    An error (bad input, an unwritable folder, a full disk) is printed as one line on
    stderr, its advice in the scripts' form (``overwrite=1``), and the script exits with
    code 1; the full traceback goes to ``<out>/idem_yade_error.log`` (or, where that
    folder cannot be written, to the same name in the system's temporary folder), and
    ``debug=1`` (or ``--debug``) raises it as it is instead.
    """
    argv = [str(a) for a in argv]
    debug = any(a.lstrip("-") in ("debug", "debug=1", "debug=true", "debug=True") for a in argv)
    argv = [a for a in argv if not a.lstrip("-").startswith("debug")]
    if debug:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
        return run_script(experiment, argv)
    try:
        return run_script(experiment, argv)
    except (SystemExit, KeyboardInterrupt):
        raise
    except Exception as exc:  # noqa: BLE001 - every error becomes one line; the traceback goes to a file
        from ..results._oserrors import exit_now, hdf5_abandoned

        where = _error_log(experiment, argv)
        text = str(exc)
        if os.environ.get("IDEM_YADE_CLI"):  # started by idem-yade run/resume: advice in its form too
            from ..cli import _with_hints

            text = _with_hints(text)
        text = re.sub(r"\b(\w+)=True\b", r"\1=1", text)  # advice in the scripts' form
        print(f"[idem_yade] {experiment}: error: {text} (traceback in {where}; debug=1 raises it)",
              file=sys.stderr, flush=True)
        if hdf5_abandoned():  # a file whose write failed: HDF5 would crash at exit
            exit_now(1)
        sys.exit(1)


def _error_log(experiment, argv):
    """Write the current exception's traceback to ``<out>/idem_yade_error.log`` (or the temp folder); its path."""
    import tempfile
    import traceback

    out = f"out/{experiment}"
    for a in argv:
        key, sep, value = a.lstrip("-").partition("=")
        if sep and key == "out":
            out = value
    for folder in (out, tempfile.gettempdir()):
        path = os.path.join(folder, "idem_yade_error.log") if os.path.isdir(folder) else None
        if path is None:
            continue
        try:
            with open(path, "w", encoding="utf-8") as fh:
                fh.write(f"yade_scripts/{experiment}.py {' '.join(argv)}\n")
                traceback.print_exc(file=fh)
            return path
        except OSError:
            continue
    return "(no writable folder for the log)"


def _setup_fields(setup):
    import dataclasses

    return {f.name: getattr(setup, f.name) for f in dataclasses.fields(setup) if f.name != "name"}


def run_script(experiment, argv=(), *, on_checkpoint=None):
    """Run one of the paper's experiments in YADE, as the scripts in yade_scripts/ do.

    Reads the parameters (:func:`script_params`) and checks them all, builds the scene
    (:mod:`idem_yade.experiments.setups`), copies it into YADE (:class:`YadeSimHost`,
    which refuses overlapping grains and a time step above the critical one), and only
    then opens the outputs and runs :class:`idem_yade.runner.loop.Simulation` to the
    target displacement (or ``max_steps`` steps), with breakage if the setup's
    ``breakage`` is on, printing progress lines (step, time, top-wall displacement and
    force, grains, steps/s). With ``resume=1`` it continues the run in ``out`` from its
    last checkpoint instead. Returns the Simulation.

    With YADE's GUI (``yade script.py`` on a display) the run goes on in a thread and
    the 3D view opens (a side view, :func:`open_view`; grains coloured by their original
    grain); ``snapshot=FILE`` saves it at the end. Otherwise (``yade -n -x``,
    ``yade-batch``) this returns when the run is done, or exits with 130 (SIGINT) or 143
    (SIGTERM) after writing a checkpoint.
    ``on_checkpoint(step, path)`` is called after each checkpoint.
    """
    from ..results.checkpoint import Checkpointer
    from ..results.output import CHECKPOINT_NAME, Recorder, check_output_dir

    setup, opt = script_params(experiment, argv)
    opt["out"] = str(opt["out"] or "").format(experiment=experiment)
    out = opt["out"]
    if opt["resume"]:
        return _resume_script(experiment, setup, opt, on_checkpoint)
    # 1. every check that needs no grain
    n_steps = setup.n_steps if opt["max_steps"] is None else opt["max_steps"]
    config = _loop.breakage_config(setup) if setup.breakage else None
    setup.check_memory()
    ck = None
    oedometer = setup.name == "oedometer"  # its programme writes the checkpoints (idem_yade.experiments.loading)
    if out:
        check_output_dir(out, opt["overwrite"])
        ck = Checkpointer(CHECKPOINT_NAME, every_steps=opt["checkpoint_every"],
                          every_seconds=opt["checkpoint_seconds"], on_write=on_checkpoint,
                          every_time=opt["checkpoint_interval"])
    # 2. the grains in YADE (overlaps, time step)
    t0 = time.perf_counter()
    scene = _run.build_scene(setup, out or None)
    from .sanity import check_loading

    check_loading(setup, scene, opt["max_steps"], allow_fast_wall=opt["allow_fast_wall"])
    params = ContactParams.from_material(scene.material, mu_wall=getattr(setup, "walls_mu", None))
    sim_host = YadeSimHost(scene, params=params, shape=opt["shape"], allow_overlap=opt["allow_overlap"],
                           allow_large_dt=opt["allow_large_dt"], motion=opt["motion"],
                           mirror_every=opt["mirror_every"])
    t_build = time.perf_counter() - t0
    print(f"[idem_yade] {experiment}: {len(scene.bodies)} grains, {len(scene.walls)} walls, dt = {setup.dt:.3g} s, "
          f"top wall {setup.top_velocity:g} m/s, {n_steps:,} steps to "
          f"{n_steps * setup.dt * setup.top_velocity * 1e3:.4g} mm; breakage {'on' if setup.breakage else 'off'}; "
          f"scene built in {t_build:.1f} s", flush=True)
    summary = _Summary(sim_host, opt["summary_every"]) if opt["summary"] else None
    run_info = dict(experiment=experiment, setup=_setup_fields(setup), engine="yade", out_dir=out,
                    n_steps=opt["max_steps"] if oedometer else n_steps,
                    vtk=True, checkpoint_every=opt["checkpoint_every"], checkpoint_seconds=opt["checkpoint_seconds"],
                    checkpoint_interval=opt["checkpoint_interval"],
                    keep_partial=opt["keep_partial"], engine_options=dict(shape=opt["shape"], motion=opt["motion"],
                                                                         mirror_every=opt["mirror_every"]))
    # a full run ends when the top wall has travelled its target, whatever the (adaptive) step
    end_time = setup.target_displacement / setup.top_velocity if opt["max_steps"] is None and not oedometer else None
    loop_cadence, rec_cadence = _run.cadence(setup)
    sim = _loop.Simulation(sim_host, 0 if oedometer else n_steps, config=config, **loop_cadence,
                          progress=_progress(sim_host),
                          progress_seconds=opt["progress_seconds"], checkpointer=None if oedometer else ck,
                          run_info=run_info, end_time=end_time)
    if summary is not None:
        sim.parts["summary"] = summary
    # 3. only now the outputs
    programme = None
    if oedometer:
        # the oedometer's stages over the same Algorithm-1 loop (idem_yade.experiments.loading)
        from ..experiments.loading import OedometerRun

        rep = scene.info.get("packing")
        if rep is not None:
            print(f"[idem_yade] packing: {rep.summary()}", flush=True)
        programme = OedometerRun(sim, setup, max_steps=opt["max_steps"])
    recorder = None
    if out:
        params = _run.run_params(setup, "yade", scene)
        if oedometer:
            from ..experiments.loading import oedometer_params

            params = oedometer_params(setup, scene, params)
        recorder = Recorder(out, params=params, overwrite=opt["overwrite"], keep_partial=opt["keep_partial"],
                            **rec_cadence, shapes=bool(getattr(setup, "record_shapes", True)))
        if programme is not None:
            programme.attach(recorder)
            programme.checkpointer = ck
        else:
            sim.recorder = recorder
        ck.path = recorder.out_dir / CHECKPOINT_NAME
    return _go(experiment, setup, sim, sim_host, recorder, summary, opt, n_steps, _scene_box(scene, setup),
               programme=programme)


def _resume_script(experiment, setup, opt, on_checkpoint):
    """``resume=1``: the run of ``opt["out"]`` from its last checkpoint, in this (empty) YADE."""
    from ..results.checkpoint import Checkpointer
    from ..results.output import CHECKPOINT_NAME, Recorder

    out = opt["out"]
    state, folder = _run.read_resume_state(out)
    run = state["run"]
    if run.get("engine") != "yade":
        raise ValueError(f"the run in {out} ran in the {run.get('engine')!r} engine; resume it with idem-yade resume")
    if run.get("experiment") != experiment:
        raise ValueError(f"the run in {out} is a {run.get('experiment')!r} run, not {experiment!r}")
    import dataclasses

    from ..experiments.setups import _SETUPS, convert_param, setup_from_dict

    defaults = {f.name: f.default for f in dataclasses.fields(_SETUPS[experiment])}
    saved = run["setup"]

    def same(a, b):
        return (tuple(a) if isinstance(a, (list, tuple)) else a) == (tuple(b) if isinstance(b, (list, tuple)) else b)

    given = {k: convert_param(k, v, defaults[k]) for k, v in (opt.get("setup_given") or {}).items()}
    changed = [f"{k}={v!r}" for k, v in given.items() if not same(v, saved.get(k))]
    if changed:
        raise ValueError(f"resume=1 continues the run in {out} with its own parameters; these differ from it: "
                         f"{', '.join(changed)}")
    setup = setup_from_dict(experiment, saved)
    sim_host = YadeSimHost.from_state(state["host"], shape=opt["shape"])
    summary = None
    if opt["summary"]:
        summary = _Summary(sim_host, opt["summary_every"], first_row=False)
        if "summary" in (state.get("parts") or {}):
            summary.set_state(state["parts"]["summary"])
    keep = opt["keep_partial"] or bool(run.get("keep_partial"))
    ck = Checkpointer(os.path.join(folder, CHECKPOINT_NAME), every_steps=run.get("checkpoint_every"),
                      every_seconds=run.get("checkpoint_seconds"), on_write=on_checkpoint,
                      every_time=run.get("checkpoint_interval"))
    recorder = Recorder.resume(folder, state["recorder"], target=out, keep_partial=keep)
    oedometer = experiment == "oedometer"
    sim = _loop.Simulation.from_state(sim_host, state, recorder=None if oedometer else recorder,
                                     progress=_progress(sim_host), progress_seconds=opt["progress_seconds"],
                                     checkpointer=None if oedometer else ck)
    if summary is not None:
        sim.parts["summary"] = summary
    programme = None
    if oedometer:  # the loading programme goes on in the stage it stopped in, and writes the checkpoints
        from ..experiments.loading import OedometerRun

        programme = OedometerRun.from_state(sim, setup, state["parts"]["oedometer"], max_steps=run.get("n_steps"))
        programme.attach(recorder)
        programme.checkpointer = ck
    end = sim._end_estimate()
    where = f"stage {programme.stage + 1} of {len(programme.stages)}" if oedometer else f"of {end:,}"
    print(f"[idem_yade] {experiment}: resuming {out} at step {sim_host.step:,} {where} "
          f"({len(sim_host.host.ids)} grains, {sim.n_events} breakages so far)", flush=True)
    views = sim_host.bodies()
    box = _scene_box(_Grains({v.id: _Grain(v.pos, v.particle) for v in views}), setup)
    return _go(experiment, setup, sim, sim_host, recorder, summary, opt, end, box, programme=programme)


class _Grain:
    """What :func:`_scene_box` reads of a body (a resumed run has no scene)."""

    def __init__(self, pos, particle):
        self.pos, self.particle = pos, particle


class _Grains:
    def __init__(self, bodies):
        self.bodies = bodies


def _progress(sim_host):
    def progress(info):
        _run.print_progress(dict(info, top_displacement=sim_host.top_displacement()))

    return progress


def _go(experiment, setup, sim, sim_host, recorder, summary, opt, n_steps, box, *, programme=None):
    """Run the simulation (in a thread with the GUI, with the 3D view of ``box``), close the outputs, plot, summarise.

    ``programme`` (an :class:`idem_yade.experiments.loading.OedometerRun`) runs the loading stages
    over ``sim`` instead of ``sim.run()``.
    """
    from ..results.checkpoint import RunInterrupted

    def finish():
        t1 = time.perf_counter()
        step0 = sim_host.step
        status = "failed"
        error = None
        try:
            if programme is not None:
                programme.run()
            else:
                sim.run()
            status = "complete"
        except KeyboardInterrupt:
            status = "interrupted"
            raise
        except OSError as exc:  # a failed write: its message says what became of the outputs
            error = exc
            raise
        finally:
            if recorder is not None:
                recorder.close(status)
                if error is not None and hasattr(error, "outcome") and not error.outcome:
                    error.outcome = recorder.outcome
        wall = time.perf_counter() - t1
        done = sim_host.step - step0
        print(f"[idem_yade] done: {done:,} steps in {wall:.1f} s ({done / max(wall, 1e-9):,.0f} steps/s), "
              f"{sim.n_events} breakages, {len(sim_host.host.ids)} grains", flush=True)
        t = sim.timings
        print(f"[idem_yade] time split: contact+integration {t['contact']:.2f} s, breakage {t['breakage']:.2f} s, "
              f"output {t['output']:.2f} s", flush=True)
        if opt["out"] and opt["plots"]:
            from ..results.plots import plot_all

            paths = plot_all(opt["out"])
            print(f"[idem_yade] {len(paths)} figures in {os.path.join(opt['out'], 'plots')}", flush=True)
        if opt["snapshot"] and view is not None:
            if save_view(view, opt["snapshot"]):
                print(f"[idem_yade] 3D view saved to {opt['snapshot']}", flush=True)
        if summary is not None:
            with open(opt["summary"], "w") as fh:
                json.dump(dict(experiment=experiment, params=setup.to_dict(), n_steps=n_steps, rows=summary.rows,
                               box=list(getattr(setup, "box", ())), events=sim.n_events, seconds=wall),
                          fh, indent=1)

    view = None
    if _gui():
        # with the 3D view: run in a thread, so the view and YADE's prompt stay live
        import threading

        try:
            view = open_view(opt["view"], box, sim_host.host.walls)
            if opt["view"] != "free":
                direction = VIEW_DIRECTIONS[opt["view"]][0]
                sim_host.host.add_hook(lambda host, result: hide_facing_walls(host.walls, direction),
                                       every=max(1, round(setup.interval("output") / setup.dt)), details=False)
        except Exception as exc:  # the view is a convenience; the run goes on without it
            log.warning("could not open YADE's 3D view: %s", exc)
        threading.Thread(target=finish, name="idem_yade run", daemon=True).start()
        return sim
    try:
        finish()
    except RunInterrupted as exc:
        print(f"[idem_yade] {exc}; continue with: yade -n -x yade_scripts/{experiment}.py out={opt['out']} resume=1",
              file=sys.stderr, flush=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        print("[idem_yade] interrupted", file=sys.stderr, flush=True)
        sys.exit(130)
    return sim
