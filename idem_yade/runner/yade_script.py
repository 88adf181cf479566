"""The YADE scripts' driver: parameters from ``name=value`` arguments and ``yade-batch`` tables, then Algorithm 1 in YADE.

Contract: imported only inside the ``yade`` executable (it imports ``yade``, as
:mod:`idem_yade.hosts.yade_host` does). :func:`script_params` turns a script's command
line (and a ``yade-batch`` table line) into an experiment setup and script options;
:func:`run_script` hands them to the one assembly of a run
(:func:`idem_yade.runner.assembly.assemble`, :func:`~idem_yade.runner.assembly.assemble_resume`)
with YADE as the host (:class:`YadeHosting`: the scene copied into
:class:`~idem_yade.hosts.yade_host.YadeSimHost`) and runs it, with progress lines, a
JSON summary and, with the GUI, YADE's 3D view. What is YADE's own stays here: the
arguments, the view, the error log. This is what every script in ``yade_scripts/`` calls.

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

__all__ = ["main", "script_params", "run_script", "YadeHosting", "open_view", "hide_facing_walls", "save_view",
           "SCRIPT_OPTIONS", "VIEW_DIRECTIONS"]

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


class YadeHosting:
    """YADE as the host of a run (:class:`~idem_yade.hosts.yade_host.YadeSimHost`), for
    :func:`idem_yade.runner.assembly.assemble` and :func:`~idem_yade.runner.assembly.assemble_resume`.

    The YADE counterpart of :class:`idem_yade.runner.assembly.StandaloneHosting`, made
    from a script's checked options (:func:`script_params`): ``shape``, ``motion``,
    ``mirror_every`` (recorded as the checkpoint's ``engine_options``, so a resume
    rebuilds the same host), ``allow_overlap`` and ``allow_large_dt``.
    """

    engine = "yade"

    def __init__(self, opt):
        self._opt = opt
        self.options = dict(shape=opt["shape"], motion=opt["motion"], mirror_every=opt["mirror_every"])

    def make(self, scene, setup):
        """The scene's grains and walls copied into YADE (it refuses overlaps and a time step above the critical one)."""
        params = ContactParams.from_material(scene.material, mu_wall=getattr(setup, "walls_mu", None))
        return YadeSimHost(scene, params=params, shape=self._opt["shape"], allow_overlap=self._opt["allow_overlap"],
                           allow_large_dt=self._opt["allow_large_dt"], motion=self._opt["motion"],
                           mirror_every=self._opt["mirror_every"])

    def restore(self, state):
        """The host of a resumed run, from its checkpoint's ``host`` part, in this (empty) YADE."""
        return YadeSimHost.from_state(state, shape=self._opt["shape"])

    def progress(self, host, report):
        """``report`` given the top wall's travel as YADE's bodies have it."""
        if report is None:
            return None

        def progress(info):
            report(dict(info, top_displacement=host.top_displacement()))

        return progress


def _summary_parts(opt):
    """The ``parts`` of the assembly: a script's :class:`_Summary` rows, with ``summary=FILE``."""
    if not opt["summary"]:
        return None

    def parts(sim_host, saved):
        summary = _Summary(sim_host, opt["summary_every"], first_row=saved is None)
        if saved and "summary" in saved:
            summary.set_state(saved["summary"])
        return {"summary": summary}

    return parts


def run_script(experiment, argv=(), *, on_checkpoint=None):
    """Run one of the paper's experiments in YADE, as the scripts in yade_scripts/ do.

    Reads the parameters (:func:`script_params`) and checks them all, then assembles the
    run with YADE as its host (:func:`idem_yade.runner.assembly.assemble` with
    :class:`YadeHosting`, the same assembly as the standalone engine's: it builds the
    scene, copies it into YADE (:class:`YadeSimHost`, which refuses overlapping grains
    and a time step above the critical one), and only then opens the outputs) and runs
    :class:`idem_yade.runner.loop.Simulation` to the target displacement (or
    ``max_steps`` steps), with breakage if the setup's ``breakage`` is on, printing
    progress lines (step, time, top-wall displacement and force, grains, steps/s). With
    ``resume=1`` it continues the run in ``out`` from its last checkpoint instead
    (:func:`~idem_yade.runner.assembly.assemble_resume`). Returns the Simulation.

    With YADE's GUI (``yade script.py`` on a display) the run goes on in a thread and
    the 3D view opens (a side view, :func:`open_view`; grains coloured by their original
    grain); ``snapshot=FILE`` saves it at the end. Otherwise (``yade -n -x``,
    ``yade-batch``) this returns when the run is done, or exits with 130 (SIGINT) or 143
    (SIGTERM) after writing a checkpoint.
    ``on_checkpoint(step, path)`` is called after each checkpoint.
    """
    setup, opt = script_params(experiment, argv)
    opt["out"] = str(opt["out"] or "").format(experiment=experiment)
    hosting = YadeHosting(opt)
    if opt["resume"]:
        return _resume_script(experiment, opt, hosting, on_checkpoint)
    run = _run.assemble(setup, opt["out"] or None, hosting, n_steps=opt["max_steps"], overwrite=opt["overwrite"],
                        keep_partial=opt["keep_partial"], progress=True, progress_seconds=opt["progress_seconds"],
                        checkpoint_every=opt["checkpoint_every"], checkpoint_seconds=opt["checkpoint_seconds"],
                        checkpoint_interval=opt["checkpoint_interval"], on_checkpoint=on_checkpoint,
                        allow_fast_wall=opt["allow_fast_wall"], parts=_summary_parts(opt))
    scene = run.scene
    n_steps = setup.n_steps if opt["max_steps"] is None else opt["max_steps"]
    print(f"[idem_yade] {experiment}: {len(scene.bodies)} grains, {len(scene.walls)} walls, dt = {setup.dt:.3g} s, "
          f"top wall {setup.top_velocity:g} m/s, {n_steps:,} steps to "
          f"{n_steps * setup.dt * setup.top_velocity * 1e3:.4g} mm; breakage {'on' if setup.breakage else 'off'}; "
          f"scene built in {run.build_seconds:.1f} s", flush=True)
    rep = scene.info.get("packing")
    if run.programme is not None and rep is not None:
        print(f"[idem_yade] packing: {rep.summary()}", flush=True)
    return _go(experiment, run, opt, n_steps, _scene_box(scene, setup))


def _resume_script(experiment, opt, hosting, on_checkpoint):
    """``resume=1``: the run of ``opt["out"]`` from its last checkpoint, in this (empty) YADE.

    The set-up parameters given with ``resume=1`` must be the run's own (ValueError
    naming those that differ): the run goes on with the set-up of its checkpoint.
    """
    import dataclasses

    from ..experiments.setups import _SETUPS, convert_param

    out = opt["out"]
    checkpoint = _run.read_resume_state(out)
    run_info = checkpoint[0]["run"]
    if run_info.get("engine") == hosting.engine and run_info.get("experiment") == experiment:
        defaults = {f.name: f.default for f in dataclasses.fields(_SETUPS[experiment])}
        saved = run_info["setup"]

        def same(a, b):
            return (tuple(a) if isinstance(a, (list, tuple)) else a) == (tuple(b) if isinstance(b, (list, tuple)) else b)

        given = {k: convert_param(k, v, defaults[k]) for k, v in (opt.get("setup_given") or {}).items()}
        changed = [f"{k}={v!r}" for k, v in given.items() if not same(v, saved.get(k))]
        if changed:
            raise ValueError(f"resume=1 continues the run in {out} with its own parameters; these differ from it: "
                             f"{', '.join(changed)}")
    run = _run.assemble_resume(out, hosting, progress=True, progress_seconds=opt["progress_seconds"],
                               keep_partial=True if opt["keep_partial"] else None, on_checkpoint=on_checkpoint,
                               parts=_summary_parts(opt), experiment=experiment, checkpoint=checkpoint)
    sim, programme = run.sim, run.programme
    end = sim._end_estimate()
    where = f"stage {programme.stage + 1} of {len(programme.stages)}" if programme is not None else f"of {end:,}"
    print(f"[idem_yade] {experiment}: resuming {out} at step {run.host.step:,} {where} "
          f"({len(run.host.host.ids)} grains, {sim.n_events} breakages so far)", flush=True)
    views = run.host.bodies()
    box = _scene_box(_Grains({v.id: _Grain(v.pos, v.particle) for v in views}), run.setup)
    return _go(experiment, run, opt, end, box)


class _Grain:
    """What :func:`_scene_box` reads of a body (a resumed run has no scene)."""

    def __init__(self, pos, particle):
        self.pos, self.particle = pos, particle


class _Grains:
    def __init__(self, bodies):
        self.bodies = bodies


def _go(experiment, run, opt, n_steps, box):
    """Run the assembled ``run`` (:meth:`~idem_yade.runner.assembly.Run.go`; in a thread with the GUI, with the
    3D view of ``box``), then print its timings, plot and write the summary; returns its Simulation."""
    from ..results.checkpoint import RunInterrupted

    sim, sim_host, setup = run.sim, run.host, run.setup
    summary = sim.parts.get("summary")

    def finish():
        t1 = time.perf_counter()
        step0 = sim_host.step
        run.go()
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
