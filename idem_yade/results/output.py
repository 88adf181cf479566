"""Run outputs: an HDF5 time series (flushed as it goes) and a VTK surface series for ParaView, fed by host-independent snapshots.

Contract: an engine (standalone or YADE-hosted) builds a :class:`Snapshot` of plain
numpy arrays in SI units, world frame, and hands it with its ``{id: ImageParticle}``
to a :class:`Recorder`; it records breakage events with
:meth:`Recorder.record_event`. Nothing here knows which engine ran. The files
(docs/design.md §7):

``<out>/timeseries.h5``
    Root attributes: ``params`` (the run parameters, JSON), ``format``,
    ``format_version``, ``euler_convention``, ``original_ids``,
    ``original_initial_pos``, ``original_initial_mass``, ``wall_ids``,
    ``wall_normal``. Five groups, each a table of equal-length, chunked, resizable
    1-D/2-D datasets (one per column), flushed after every write:

    - ``series``: one row per output step. ``step``, ``time`` (s),
      ``top_displacement`` (m, travel of the top wall into the domain),
      ``top_force``/``bottom_force`` (N, compressive force the grains put on the wall,
      ``-F·n``), ``top_force_vec``/``bottom_force_vec`` (3, N), ``wall_pos``/``wall_force``
      (W, 3), ``grain_count`` (breakable grains), ``fine_body_count`` (unbreakable fine bodies), ``mass_total`` (kg), ``mass_fraction_min/mean/max``
      (the paper's mass fraction, grain mass / mass of its original grain, Fig. 15),
      ``mass_share_min/mean/max`` (grain mass / initial total mass), ``mean_displacement`` (m) and
      ``original_displacement`` (O, 3) (Fig. 16), ``kinetic_energy``,
      ``kinetic_energy_translational``, ``kinetic_energy_rotational`` (J, Fig. 16),
      ``euler`` (O, 3, rad, Fig. 17), ``largest_id`` (O,), ``largest_quat`` (O, 4),
      ``largest_mass_fraction`` (O,), ``mean_contact_force``/``max_contact_force`` (N,
      grain-grain contacts, Fig. 18), ``n_contacts``, ``n_wall_contacts``,
      ``grain_offset``, ``contact_offset``, ``contact_count`` (row ranges in the long
      tables), ``dt`` (s, the time step in force), ``dt_min``/``dt_max`` (s, the smallest
      and largest step since the previous row; NaN when the engine did not say); the fines
      and the mass balance: ``fines_mass`` (kg), ``fines_volume``
      (m³), ``fines_momentum`` (3, kg·m/s), ``fines_mass_original`` (O, kg: the fines of
      each original grain, in ``original_ids`` order), ``mass_balance`` ((grains + fines −
      initial) / initial); the grading: ``grading_passing`` (K, mass fraction passing
      each sieve of the root attribute ``grading_sieves``, fines included),
      ``relative_breakage`` (B_r, Einav 2007, against the fractal grading D = 2.5 from
      ``grading_d_max``, the largest original grain, to ``grading_d_min``, the minimum
      fragment); the energy account (J, :class:`idem_yade.results.analysis.EnergyAccount`):
      ``energy_wall_work``, ``energy_gravity_work``, ``energy_elastic``,
      ``energy_kinetic``, ``energy_damping``, ``energy_friction``, ``energy_fines``,
      ``energy_breakage``, ``energy_residual``. Columns a snapshot does not give are
      NaN.
    - ``grains``: per-grain state, a long table: ``step``, ``id``, ``original_id``,
      ``parent_id``, ``generation``, ``mass``, ``mass_fraction`` (mass / mass of its
      original grain), ``pos`` (3), ``quat`` (4), ``vel`` (3), ``angvel`` (3),
      ``strength`` (Pa, NaN if not given).
    - ``contacts``: the contact network (Fig. 19), a long table: ``step``, ``pair``
      (2), ``wall`` (bool), ``force`` (3, N), ``point`` (3, m).
    - ``events``: one row per breakage event: ``step``, ``time``, ``parent``,
      ``n_fragments``, ``fragments`` and ``masses`` (variable-length; empty for a
      comminution), ``sigma_v``, ``sigma_T`` (Pa), ``n_couples``, ``mechanism`` (utf-8
      string), ``fines_mass`` (kg), ``min_fragment_volume`` (m³) and
      ``min_fragment_limit`` ("fraction", "size" or "voxels": what set the minimum
      fragment; "voxels" when the voxel floor binds).
    - ``shapes``: one row per grain id, computed once when the grain first appears
      (Fig. 21): ``id``, ``step``, ``original_id``, ``parent_id``, ``generation``,
      ``mass``, the descriptors of :data:`idem_yade.results.analysis.SHAPE_FIELDS` (the
      paper's Eqs. 17-20 under its names: ``elongation`` L/S, ``roughness`` A/V in 1/m,
      ``aspect_ratio`` >= 1, ``sphericity``; and ``elongation_li``, ``flatness``,
      ``convexity``, ``hull_area_ratio``), ``principal_axes`` (3, m), ``box_sides`` (3,
      m), ``equivalent_diameter`` (m).

    Euler angles (``euler``) are those of the **material rotation since the start** of
    the heaviest grain descended from each original grain, in the extrinsic x-y-z
    convention of :func:`idem_yade.results.analysis.euler_angles`: a fragment inherits the
    rotation its parent had undergone when it was last recorded, so the curves start at
    0 and stay continuous through breakage (a fragment's principal frame differs from
    its parent's). ``largest_quat`` is that grain's raw orientation.

``<out>/checkpoint.h5``
    The run's last checkpoint (:mod:`idem_yade.results.checkpoint`), if it writes any.

Overwriting a run: with ``overwrite=True`` and a non-empty ``<out>``, the new run is
written into ``.<name>.partial`` beside it and moved into ``<out>`` only when it finishes
(or, with ``keep_partial=True``, when it stops early); a failed overwrite leaves the
previous run as it was, and an interrupted one keeps its partial folder (with its
checkpoint) for ``idem-yade resume <out>``.

``<out>/vtk/grains_NNNNNN.vtu`` and ``<out>/vtk/grains.pvd``
    One XML unstructured grid (binary, zlib) per VTK frame: the marching-cubes surface
    of every grain (triangles, cached per grain id, placed by pos/quat) and each wall
    as a quad spanning the domain box. Cell data: ``body_id``, ``parent_id``,
    ``generation``, ``original_id``, ``kind`` (0 grain, 1 wall, 2 fine body), ``fracture`` (1 for a
    fragment's triangles on fracture faces: more than a voxel inside its original
    grain, whose grid frame every fragment shares), ``velocity``,
    ``angular_velocity``; point data: ``velocity`` (rigid-body velocity of the
    vertex). The FieldData of each frame holds the units of these fields (and of the
    points, m), one array per field named ``"<field> [<unit>]"`` (:data:`VTK_UNITS`).
    ``grains.pvd`` (rewritten atomically after each frame) lists the frames
    with ``timestep`` = time in s. Besides every ``vtk_every`` steps, a frame is
    written at the first record after the first breakage event, so that the first
    fracture is in the series (the renderings of :mod:`idem_yade.results.render` show it).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
from pathlib import Path

import numpy as np

from . import analysis as _an
from ._oserrors import WriteError, abandon, install_quiet_hook, require_writable, write_error
from ._vtk import VTK_UNITS, _add_units, _wall_quad, _write_pvd
from .analysis import SHAPE_FIELDS, TIMESERIES_NAME
from ._timeseries import (_CONTACT_COLUMNS, _EVENT_COLUMNS, _GRAIN_COLUMNS, _SHAPE_COLUMNS, CHECKPOINT_NAME,
                          EULER_CONVENTION, FORMAT_VERSION, N_SIEVES, PARAM_KEYS, UNITS, Snapshot,
                          _json_default, _series_columns, _Table)

__all__ = ["Snapshot", "Recorder", "FORMAT_VERSION", "EULER_CONVENTION", "PARAM_KEYS", "CHECKPOINT_NAME", "UNITS",
           "staging_dir", "check_output_dir", "WriteError"]

log = logging.getLogger(__name__)


def _reached(time, target, rtol=1.0e-10):
    """Whether ``time`` (s) is at or past ``target`` (s) to ``rtol`` of it: the hosts' landing tolerance
    (:data:`idem_yade.mechanics.timestep.LANDING_RTOL`; results does not import mechanics)."""
    return time >= target - rtol * abs(target)


#: What a run owns in its output folder (an overwrite replaces these and nothing else):
#: (sub-folder or "", glob pattern).
_OWN_FILES = (("", TIMESERIES_NAME), ("", CHECKPOINT_NAME), ("vtk", "grains*"), ("plots", "*.png"))


# ---------------------------------------------------------------------------
# the output folder
# ---------------------------------------------------------------------------

def staging_dir(out_dir):
    """Where an overwrite of ``out_dir`` is written until it finishes: ``.<name>.partial`` beside it."""
    out = Path(out_dir)
    return out.parent / f".{out.name}.partial"


def check_output_dir(out_dir, overwrite):
    """Check that a run may write ``out_dir``, touching nothing; returns whether it replaces an earlier run.

    Raises FileExistsError for a path that is a file, or a non-empty folder without
    ``overwrite``; :class:`~idem_yade.results._oserrors.WriteError` (an OSError naming
    the folder) where no file can be created: the folder, its nearest existing parent
    if it does not exist yet, and for an overwrite the parent that holds the staging
    folder (a temporary file is created and removed there). True means a non-empty
    folder that the run will replace (through :func:`staging_dir`).
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"output path {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"output directory {out} exists and is not empty; choose another one or pass overwrite=True"
            )
        require_writable(out)
        require_writable(out.resolve().parent)
        return True
    require_writable(out)
    return False


# ---------------------------------------------------------------------------
# the recorder
# ---------------------------------------------------------------------------

class Recorder:
    """Write a run's time series, events and VTK frames as it goes (docs/design.md §7).

    Parameters
    ----------
    out_dir : str or Path
        Output directory; created if needed.
    params : dict, keyword-only
        Run parameters, stored as JSON in the ``params`` attribute of the time series.
        The plots' captions read :data:`PARAM_KEYS` (``sigma_B``, ``kn``, ``mu``, ``dt``,
        ``loading_rate``); ``domain`` sets the box the wall quads span.
    overwrite : bool
        An existing non-empty ``out_dir`` is refused (``FileExistsError``) unless True;
        then the run is written into :func:`staging_dir` (``.<name>.partial`` beside
        ``out_dir``) and replaces this module's files in ``out_dir`` (``timeseries.h5``,
        ``checkpoint.h5``, ``vtk/grains*``, ``plots/*.png``; nothing else) only when
        :meth:`close` says it is complete.
    keep_partial : bool
        With a staged overwrite: also replace the old run when this one fails or is
        interrupted (default: a failed one is discarded, an interrupted one is kept in
        the staging folder, the old run untouched either way).
    h5_every, vtk_every : int or None
        Minimum number of steps between two time-series rows / VTK frames; the first
        snapshot is always written. ``vtk_every=None`` (and no ``vtk_interval``) writes no VTK.
    h5_interval, vtk_interval : float or None
        Instead: the minimum simulated time between two rows / frames, s (a snapshot
        within 1e-10 of it counts, as :func:`idem_yade.mechanics.timestep.reached` says); the
        runs give their cadence so, in time (DESIGN.md §4).
    shapes : bool
        Compute the shape descriptors of every new grain id (``idem_yade.particles.shape``,
        once per id) into the ``shapes`` table.
    domain : ((3,), (3,)) or None
        Box (m) that the wall quads span; default ``params["domain"]``, else the
        grains' extent (bounding spheres) in the first VTK frame.

    Use it as a context manager (an exception marks the run failed, a
    KeyboardInterrupt interrupted), or call :meth:`close`. The file stays consistent
    after each write, so a run killed between writes leaves every row it wrote.
    Engines should call :meth:`wants` before building a snapshot.
    """

    #: (class defaults: the state of a recorder of before the time cadence has none)
    h5_interval = vtk_interval = _last_h5_time = _last_vtk_time = None

    def __init__(self, out_dir, *, params, overwrite=False, keep_partial=False, h5_every=1, vtk_every=1, shapes=True,
                 domain=None, h5_interval=None, vtk_interval=None):
        import h5py

        if not isinstance(params, dict):
            raise TypeError(f"params must be a dict of run parameters, got {type(params).__name__}")
        self.h5_every = self._every("h5_every", h5_every)
        self.vtk_every = None if vtk_every is None else self._every("vtk_every", vtk_every)
        self.h5_interval = None if h5_interval is None else self._interval("h5_interval", h5_interval)
        self.vtk_interval = None if vtk_interval is None else self._interval("vtk_interval", vtk_interval)
        self.shapes = bool(shapes)
        self.params = dict(params)
        box = domain if domain is not None else self.params.get("domain")
        if box is not None:
            box = np.asarray(box, dtype=np.float64)
            if box.shape != (2, 3) or not np.all(box[1] > box[0]):
                raise ValueError(
                    f"domain must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with max > min, got {box.tolist()}"
                )
        self._box = box
        params_json = json.dumps(self.params, default=_json_default, sort_keys=True)
        #: the folder the run is for; :attr:`out_dir` is where it writes (the staging folder of an overwrite)
        self.target = Path(out_dir)
        self.keep_partial = bool(keep_partial)
        self.out_dir = self._prepare_dir(self.target, overwrite)
        self._staged = self.out_dir != self.target

        self.h5_path = self.out_dir / TIMESERIES_NAME
        install_quiet_hook()  # h5py's reports of a failed write are one WriteError, not hundreds of lines
        self._file = h5py.File(self.h5_path, "w")
        f = self._file
        f.attrs["format"] = "idem_yade.timeseries"
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["params"] = params_json
        f.attrs["euler_convention"] = EULER_CONVENTION
        self._grains = _Table(f.create_group("grains"), _GRAIN_COLUMNS, 4096)
        self._contacts = _Table(f.create_group("contacts"), _CONTACT_COLUMNS, 4096)
        self._events = _Table(f.create_group("events"), _EVENT_COLUMNS, 256)
        self._shapes = _Table(f.create_group("shapes"), _SHAPE_COLUMNS, 256)
        self._series = None
        f.flush()

        self._originals = None  # (ids, pos0, mass0)
        self._grading = None  # (sieves, d_min, d_max, initial sizes, initial masses)
        self._wall_ids = None
        self._top0 = None
        self._last_h5 = None
        self._last_vtk = None
        self._material = {}     # id -> B with material rotation M(t) = q(t) ⊗ B
        self._material_now = {}  # id -> M at its last sight
        self._shape_done = set()
        self._meshes = {}       # id -> (particle, verts_body, faces, fracture flags)
        self._deep = {}         # original id -> (its field as float32, field origin, voxel size)
        self._vtk_after_break = False  # a VTK frame is due after the first breakage event
        self._frames = []
        self._closed = False
        self._h5_failed = self._write_failed = False  # a write failed (the file is abandoned if it was HDF5's)
        self.outcome = ""  # what close() did with the outputs, in words

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _every(name, v):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1 (steps), got {v!r}")
        return int(v)

    @staticmethod
    def _interval(name, v):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or not (math.isfinite(float(v)) and float(v) > 0.0):
            raise ValueError(f"{name} must be a finite time > 0 s, got {v!r}")
        return float(v)

    @staticmethod
    def _prepare_dir(out, overwrite):
        """The folder to write into: ``out`` itself, or its staging folder for an overwrite."""
        if check_output_dir(out, overwrite):
            stage = staging_dir(out)
            if stage.exists():
                log.warning("removing %s, the partial run of an earlier overwrite of %s", stage, out)
                shutil.rmtree(stage)
            stage.mkdir(parents=True)
            log.info("overwriting %s: writing into %s until the run is complete", out, stage)
            return stage
        out.mkdir(parents=True, exist_ok=True)
        return out

    # ------------------------------------------------------------------ context
    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            status = "complete"
        elif issubclass(exc_type, KeyboardInterrupt):  # also checkpoint.RunInterrupted (SIGINT, SIGTERM)
            status = "interrupted"
        else:
            status = "failed"
        self.close(status)
        if isinstance(exc, WriteError) and not exc.outcome:
            exc.outcome = self.outcome
        return False

    @contextlib.contextmanager
    def _writing(self, path, *, hdf5):
        """Turn an OSError of the writes inside into a one-line :class:`WriteError` naming ``path``.

        A failed HDF5 write leaves the file in a state HDF5 can neither flush nor close:
        the recorder then never touches it again (:func:`~idem_yade.results._oserrors.abandon`).
        """
        try:
            yield
        except (OSError, RuntimeError) as exc:
            err = write_error(exc, path)
            if err is None:
                raise
            if hdf5 or self._h5_failed:
                self._h5_failed = True
                abandon(self, exc)  # exc: its traceback holds h5py objects of the file too
            self._write_failed = True
            raise err from None

    def close(self, status="complete"):
        """Flush and close the time series (idempotent).

        ``status`` (``"complete"``, ``"interrupted"`` or ``"failed"``) matters for a
        staged overwrite: a complete run (or any, with ``keep_partial``) replaces the old
        run's files in :attr:`target`; an interrupted one stays in the staging folder if
        it wrote a checkpoint (resume it with ``idem-yade resume``); a failed one is
        removed. The old run is untouched unless replaced.
        """
        if status not in ("complete", "interrupted", "failed"):
            raise ValueError(f"status must be 'complete', 'interrupted' or 'failed', got {status!r}")
        if self._closed:
            return
        self._closed = True
        error = None
        if not self._h5_failed:
            try:
                self._file.flush()
                self._file.close()
            except (OSError, RuntimeError) as exc:
                error = write_error(exc, self.h5_path)
                if error is None:
                    raise
                self._h5_failed = self._write_failed = True
                abandon(self)
                status = "failed"
        # after a failed write the error message carries the outcome (one line); else it is logged
        say = log.info if self._write_failed else log.warning
        if not self._staged:
            ck = self.out_dir / CHECKPOINT_NAME
            self.outcome = (f"the outputs written so far are in {self.out_dir}"
                            + (f", its last checkpoint in {ck} (idem-yade resume {self.target})" if ck.is_file()
                               else "") if status != "complete" else "")
        elif status == "complete" or self.keep_partial:
            self._swap()
            self.outcome = "" if status == "complete" else f"the {status} run replaced the previous one in " \
                                                            f"{self.target} (keep_partial)"
            if status != "complete":
                say("%s", self.outcome)
        elif status == "interrupted" and (self.out_dir / CHECKPOINT_NAME).is_file():
            self.outcome = (f"the previous run in {self.target} is unchanged; the interrupted run is kept in "
                            f"{self.out_dir} (idem-yade resume {self.target} continues it and then replaces the "
                            "previous run)")
            say("%s", self.outcome)
        else:
            shutil.rmtree(self.out_dir, ignore_errors=True)
            self.outcome = f"the {status} overwrite was discarded; the previous run in {self.target} is unchanged"
            say("%s", self.outcome)
        if error is not None:
            error.outcome = self.outcome
            raise error

    def _swap(self):
        """Move the staged run into :attr:`target`, replacing the old run's own files (one rename each)."""
        stage, target = self.out_dir, self.target
        old = {p.relative_to(target) for sub, pattern in _OWN_FILES
               for p in ((target / sub).glob(pattern) if (target / sub).is_dir() else ()) if p.is_file()}
        new = sorted(p.relative_to(stage) for p in stage.rglob("*") if p.is_file())
        for rel in new:
            (target / rel).parent.mkdir(parents=True, exist_ok=True)
            os.replace(stage / rel, target / rel)
        for rel in old - set(new):
            (target / rel).unlink(missing_ok=True)
        shutil.rmtree(stage, ignore_errors=True)
        self.out_dir = target
        self.h5_path = target / TIMESERIES_NAME
        self._staged = False
        log.info("the run replaced the previous outputs in %s", target)

    @property
    def closed(self):
        return self._closed

    def _check_open(self):
        if self._closed:
            raise RuntimeError(f"the Recorder of {self.out_dir} is closed")

    # ------------------------------------------------------------------ checkpoints
    #: Attributes that are not the recorder's state (files, caches, where it writes).
    _NOT_STATE = frozenset({"_file", "_meshes", "out_dir", "target", "h5_path", "_closed", "_staged",
                            "keep_partial", "params", "_extra", "_h5_failed", "_write_failed", "outcome"})

    def get_state(self):
        """The recorder's state for a checkpoint (flushes the file first).

        Generic over its attributes (all but :attr:`_NOT_STATE`): the cadence, the
        originals and walls of the run, the last written steps, the material rotations
        behind ``euler``, the grains whose shapes are done, the VTK frames; each table
        of ``timeseries.h5`` as its group name and row count (``tables``; the
        experiments' own tables of :meth:`record_extra` in ``extra``).
        """
        import copy

        self._check_open()
        with self._writing(self.h5_path, hdf5=True):
            self._file.flush()
        tables, attrs = {}, {}
        for k, v in vars(self).items():
            if k in self._NOT_STATE:
                continue
            if isinstance(v, _Table):
                tables[k] = (v.group.name.strip("/"), int(v.n))
            else:
                attrs[k] = copy.deepcopy(v)
        # the experiments' own tables (record_extra), by name
        extra = {g: (t.group.name.strip("/"), int(t.n)) for g, t in getattr(self, "_extra", {}).items()}
        return {"tables": tables, "attrs": attrs, "extra": extra}

    @classmethod
    def resume(cls, out_dir, state, *, target=None, keep_partial=False):
        """Reopen the ``timeseries.h5`` in ``out_dir`` where :meth:`get_state` left it, to go on appending.

        Every table is cut back to the rows it had at the checkpoint (a run killed
        later wrote more), the VTK frames after it are removed, and recording continues
        exactly as if the run had not stopped. ``target``: the folder the run is for,
        when ``out_dir`` is the staging folder of an overwrite (see :func:`staging_dir`).
        ValueError names the file when it cannot be read or does not match the state.
        """
        import h5py

        self = object.__new__(cls)
        self.out_dir = Path(out_dir)
        self.target = Path(out_dir) if target is None else Path(target)
        self._staged = self.out_dir != self.target
        self.keep_partial = bool(keep_partial)
        self.h5_path = self.out_dir / TIMESERIES_NAME
        if not self.h5_path.is_file():
            raise FileNotFoundError(f"no {TIMESERIES_NAME} in {self.out_dir} to resume")
        try:
            self._file = h5py.File(self.h5_path, "r+")
        except OSError as exc:
            raise ValueError(f"{self.h5_path} cannot be opened to resume the run ({exc}); it is damaged") from None
        f = self._file
        try:
            if f.attrs.get("format") != "idem_yade.timeseries":
                raise ValueError(f"{self.h5_path} is not an idem_yade time series")
            self.params = json.loads(f.attrs["params"])
            for k, (group, n) in state["tables"].items():
                if group not in f:
                    raise ValueError(f"{self.h5_path} has no table {group!r}: it does not belong to the checkpoint")
                setattr(self, k, _Table.attach(f[group], n))
            extra = state.get("extra") or {}
            for g, (group, n) in extra.items():
                if group not in f:
                    raise ValueError(f"{self.h5_path} has no table {group!r}: it does not belong to the checkpoint")
            if extra:
                self._extra = {g: _Table.attach(f[group], n) for g, (group, n) in extra.items()}
        except (ValueError, KeyError, OSError) as exc:
            f.close()
            if isinstance(exc, ValueError):
                raise
            raise ValueError(f"{self.h5_path} does not match the checkpoint ({exc})") from None
        for k, v in state["attrs"].items():
            setattr(self, k, v)
        self._meshes = {}
        self._closed = False
        self._h5_failed = self._write_failed = False
        self.outcome = ""
        f.flush()
        vtk_dir = self.out_dir / "vtk"
        if vtk_dir.is_dir():
            keep = {name for _, name in self._frames}
            for p in vtk_dir.glob("grains_*.vtu"):
                if p.name not in keep:
                    p.unlink()
            if self._frames:
                _write_pvd(vtk_dir / "grains.pvd", self._frames)
        log.info("resuming %s after step %s", self.h5_path, self._last_h5)
        return self

    # ------------------------------------------------------------------ cadence
    def _due(self, last, every, step):
        return every is not None and (last is None or step - last >= every)

    @property
    def writes_vtk(self):
        """Whether VTK frames are written (a ``vtk_every`` or a ``vtk_interval`` was given)."""
        return self.vtk_every is not None or self.vtk_interval is not None

    def _due_h5(self, step, time):
        if self.h5_interval is None or time is None:
            return self._due(self._last_h5, self.h5_every, step)
        return self._last_h5 is None or _reached(time, self._last_h5_time + self.h5_interval)

    def _due_vtk(self, step, time):
        if not self.writes_vtk:
            return False
        if self.vtk_interval is None or time is None:
            return self._due(self._last_vtk, self.vtk_every, step)
        return self._last_vtk is None or _reached(time, self._last_vtk_time + self.vtk_interval)

    def wants(self, step, time=None):
        """Whether :meth:`record` at ``step`` (and ``time``, s) would write anything (so the engine can skip
        building a snapshot)."""
        return (self._due_h5(step, time) or self._due_vtk(step, time)
                or (self._vtk_after_break and step != self._last_vtk))

    # ------------------------------------------------------------------ recording
    def record(self, snapshot, particles=None, *, descriptors=None, force=False, force_frame=None):
        """Write what is due at this snapshot: a time-series row and/or a VTK frame.

        Parameters
        ----------
        snapshot : Snapshot
        particles : dict {id: ImageParticle} or None
            At least the grains of the snapshot; needed for VTK frames and shape
            descriptors (meshes and descriptors are computed once per id and cached).
        descriptors : dict {id: ShapeDescriptors or mapping} or None
            Precomputed shape descriptors, used instead of computing them.
        force : bool
            Write both now regardless of ``h5_every``/``vtk_every`` (e.g. the last step),
            unless this step is already written.
        force_frame : bool or None
            Whether ``force`` forces the VTK frame too (None: it does); False writes a
            forced row with a frame only when one is due.

        Returns
        -------
        bool
            Whether anything was written.
        """
        self._check_open()
        if not isinstance(snapshot, Snapshot):
            raise TypeError(f"record() takes a Snapshot, got {type(snapshot).__name__}")
        s = snapshot
        if self._last_h5 is not None and s.step < self._last_h5:
            raise ValueError(f"snapshot step {s.step} is before the last recorded step {self._last_h5}")
        self._init_run(s)
        self._track_material(s)
        # force=True never writes the same step twice (e.g. a final call at a step just written)
        do_h5 = (force and s.step != self._last_h5) or self._due_h5(s.step, s.time)
        frame = force if force_frame is None else bool(force and force_frame)
        do_vtk = self.writes_vtk and (
            ((frame or self._vtk_after_break) and s.step != self._last_vtk)
            or self._due_vtk(s.step, s.time))
        if do_h5 or do_vtk:
            self._prune(s)
        if do_h5:
            with self._writing(self.h5_path, hdf5=True):
                self._write_h5(s, particles, descriptors)
            self._last_h5 = s.step
            self._last_h5_time = float(s.time)
        if do_vtk:
            with self._writing(self.out_dir / "vtk", hdf5=False):
                self._write_vtk(s, particles)
            self._last_vtk = s.step
            self._last_vtk_time = float(s.time)
            self._vtk_after_break = False
        return bool(do_h5 or do_vtk)

    @property
    def last_row_step(self):
        """Step of the last ``series`` row written (None before the first)."""
        return self._last_h5

    def record_extra(self, group, row, *, units=None):
        """Append one row to an experiment's own table ``group`` of the time series and flush.

        ``row`` maps column names to scalars or fixed-shape arrays; the table is made at
        the first call with those columns (float64 for floats, int64 for integers, the
        trailing shape of each value) and every later row must have the same columns. An
        experiment uses it for what only it measures (e.g. the oedometer's void ratio),
        one row per ``series`` row, with the same ``step``. ``units`` (``{column: unit}``,
        given with the first row) become the datasets' ``units`` attributes; a column
        without one gets ``"?"`` and a warning.
        """
        self._check_open()
        tables = self.__dict__.setdefault("_extra", {})
        if group in ("series", "grains", "contacts", "events", "shapes"):
            raise ValueError(f"record_extra: {group!r} is one of the recorder's own tables")
        table = tables.get(group)
        if table is None:
            cols = {}
            for name, v in row.items():
                a = np.asarray(v)
                kind = "i8" if np.issubdtype(a.dtype, np.integer) or a.dtype == bool else "f8"
                cols[name] = (kind, a.shape)
            units = dict(units or {})
            missing = sorted(set(cols) - set(units))
            if missing:
                log.warning("record_extra: table %r has no units for %s", group, missing)
            units.update({name: "?" for name in missing})
            table = tables[group] = _Table(self._file.create_group(group), cols, 256, units=units)
        elif set(row) != set(table.columns):
            raise KeyError(f"record_extra: {group!r} has columns {sorted(table.columns)}, got {sorted(row)}")
        with self._writing(self.h5_path, hdf5=True):
            table.append({k: [v] for k, v in row.items()})
            self._file.flush()

    def record_event(self, step, time, parent, fragments, masses, sigma_v, sigma_T, mechanism, *, n_couples=0,
                     fines_mass=0.0, min_fragment_volume=math.nan, min_fragment_limit=""):
        """Append a breakage event (docs/design.md §5) to the ``events`` table and flush.

        Parameters
        ----------
        step : int
        time : float, s
        parent : int — id of the grain that broke
        fragments : sequence of int — ids of its fragments
        masses : sequence of float — their masses, kg (same length)
        sigma_v, sigma_T : float — von Mises and Tresca stresses at failure, Pa
        mechanism : str — "splitting", "chipping", "fragmentation" or "comminution" (any text is kept)
        n_couples : int — number of contact couples (fracture surfaces)
        fines_mass : float — kg that left as fines (the whole grain for a comminution)
        min_fragment_volume : float — m³, the minimum fragment applied (NaN: not given)
        min_fragment_limit : str — what set it: "fraction", "size" or "voxels" (the floor)
        """
        self._check_open()
        frag = np.asarray(fragments, dtype=np.int64).reshape(-1)
        m = np.asarray(masses, dtype=np.float64).reshape(-1)
        if frag.size != m.size:
            raise ValueError(f"record_event: {frag.size} fragments but {m.size} masses")
        fines_mass = float(fines_mass)
        if not (math.isfinite(fines_mass) and fines_mass >= 0.0):
            raise ValueError(f"record_event: fines_mass must be finite and >= 0 kg, got {fines_mass!r}")
        if frag.size == 0 and fines_mass == 0.0:
            raise ValueError("record_event: a breakage event needs at least one fragment or some fines")
        if not isinstance(mechanism, str):
            raise TypeError(f"record_event: mechanism must be a str, got {mechanism!r}")
        if self.writes_vtk and self._events.n == 0:
            self._vtk_after_break = True  # the first fracture gets a VTK frame at the next record
        with self._writing(self.h5_path, hdf5=True):
            self._append_event({
            "step": [int(step)], "time": [float(time)], "parent": [int(parent)], "n_fragments": [frag.size],
            "fragments": [frag], "masses": [m], "sigma_v": [float(sigma_v)], "sigma_T": [float(sigma_T)],
            "n_couples": [int(n_couples)], "mechanism": [mechanism], "fines_mass": [fines_mass],
            "min_fragment_volume": [float(min_fragment_volume)], "min_fragment_limit": [str(min_fragment_limit)],
            })

    def _append_event(self, row):
        self._events.append(row)
        self._file.flush()

    # ------------------------------------------------------------------ internals
    def _init_run(self, s):
        if self._originals is not None:
            if self._wall_ids is not None and not np.array_equal(s.wall_ids, self._wall_ids):
                raise ValueError(f"wall ids changed during the run: {self._wall_ids.tolist()} → {s.wall_ids.tolist()}")
            return
        if s.initial_ids is not None:
            ids0, pos0, m0 = s.initial_ids, s.initial_pos, s.initial_mass
        else:
            if np.any(s.parent_ids != -1):
                raise ValueError(
                    "the first recorded snapshot has fragments: give Snapshot.initial_ids/initial_pos/initial_mass"
                )
            ids0, pos0, m0 = s.ids, s.pos, s.mass
        order = np.argsort(ids0)
        self._originals = (ids0[order], pos0[order], m0[order])
        self._wall_ids = s.wall_ids.copy()
        f = self._file
        f.attrs["original_ids"] = self._originals[0]
        f.attrs["original_initial_pos"] = self._originals[1]
        f.attrs["original_initial_mass"] = self._originals[2]
        f.attrs["wall_ids"] = s.wall_ids
        f.attrs["wall_normal"] = s.wall_normal
        f.attrs["top_wall"] = -1 if s.top_wall is None else s.top_wall
        f.attrs["bottom_wall"] = -1 if s.bottom_wall is None else s.bottom_wall
        self._series = _Table(f.create_group("series"), _series_columns(ids0.size, s.wall_ids.size), 256)
        self._init_grading(s)
        if s.top_wall is not None:
            k = int(np.flatnonzero(s.wall_ids == s.top_wall)[0])
            self._top0 = s.wall_pos[k].copy()

    def _init_grading(self, s):
        """Sieves of the grading, from the original grains' sizes (first snapshot) and the minimum fragment."""
        f = self._file
        self._grading = None
        if s.size is None or s.min_size is None or s.n_grains == 0:
            return
        orig = s.parent_ids == -1
        sizes0, masses0 = (s.size[orig], s.mass[orig]) if orig.any() else (s.size, s.mass)
        d_max = float(sizes0.max())
        d_min = float(s.min_size)
        if not d_min < d_max:
            log.warning("minimum fragment %.4g m is not below the largest grain %.4g m: no grading recorded",
                        d_min, d_max)
            return
        sieves = _an.sieve_sizes(d_min, d_max, N_SIEVES)
        self._grading = (sieves, d_min, d_max, sizes0.copy(), masses0.copy())
        f.attrs["grading_sieves"] = sieves
        f.attrs["grading_d_min"] = d_min
        f.attrs["grading_d_max"] = d_max
        f.attrs["grading_fractal_dimension"] = _an.FRACTAL_DIMENSION
        f.attrs["grading_initial_sizes"] = sizes0
        f.attrs["grading_initial_masses"] = masses0

    def _grading_row(self, s):
        if self._grading is None or s.size is None:
            return np.full(N_SIEVES, np.nan), math.nan
        sieves, d_min, d_max, sizes0, masses0 = self._grading
        if s.n_grains == 0 and s.fines_mass == 0.0:
            return np.full(N_SIEVES, np.nan), math.nan
        passing = _an.grading_curve(s.size, s.mass, sieves, fines_mass=s.fines_mass)
        br = _an.relative_breakage(s.size, s.mass, sizes0, masses0, d_min, d_max, fines_mass=s.fines_mass)
        return passing, br

    def _track_material(self, s):
        """Update the material rotation of every grain (see the module docstring)."""
        for k, gid in enumerate(s.ids.tolist()):
            q = s.quat[k] / np.linalg.norm(s.quat[k])
            b = self._material.get(gid)
            if b is None:
                if s.parent_ids[k] == -1:
                    b = _an.quat_conjugate(q)
                else:
                    anc = self._material_now.get(int(s.parent_ids[k]), self._material_now.get(int(s.original_ids[k])))
                    ident = np.array([1.0, 0.0, 0.0, 0.0])
                    b = _an.quat_multiply(_an.quat_conjugate(q), ident if anc is None else anc)
                self._material[gid] = b
            self._material_now[gid] = _an.quat_multiply(q, b)

    def _prune(self, s):
        alive = set(s.ids.tolist())
        for gid in [g for g in self._meshes if g not in alive]:
            del self._meshes[gid]

    def _force_of(self, s, wall):
        if wall is None:
            return np.full(3, np.nan), math.nan
        k = int(np.flatnonzero(s.wall_ids == wall)[0])
        return s.wall_force[k], float(_an.wall_axial_force(s.wall_force[k], s.wall_normal[k]))

    def _write_h5(self, s, particles, descriptors):
        ids0, pos0, m0 = self._originals
        g, c = s.n_grains, s.n_contacts
        if self.shapes:
            self._write_shapes(s, particles, descriptors)
        grain_offset, contact_offset = self._grains.n, self._contacts.n
        step_col = np.full(g, s.step, dtype=np.int64)
        fractions = _an.grain_mass_fractions(s.mass, s.original_ids, ids0, m0)
        self._grains.append({
            "step": step_col, "id": s.ids, "original_id": s.original_ids, "parent_id": s.parent_ids,
            "generation": s.generation, "mass": s.mass, "mass_fraction": fractions, "pos": s.pos, "quat": s.quat,
            "vel": s.vel,
            "angvel": s.angvel, "strength": s.strength,
        })
        self._contacts.append({
            "step": np.full(c, s.step, dtype=np.int64), "pair": s.contact_pairs, "wall": s.contact_wall,
            "force": s.contact_force, "point": s.contact_point,
        })
        top_vec, top_f = self._force_of(s, s.top_wall)
        bot_vec, bot_f = self._force_of(s, s.bottom_wall)
        if s.top_displacement is not None:
            top_disp = s.top_displacement
        elif s.top_wall is not None and self._top0 is not None:
            k = int(np.flatnonzero(s.wall_ids == s.top_wall)[0])
            top_disp = float(np.dot(s.wall_pos[k] - self._top0, s.wall_normal[k]))
        else:
            top_disp = math.nan
        mf = _an.MassFractions.of(fractions)
        share = _an.mass_shares(s.mass, float(m0.sum()))
        disp = _an.original_displacements(s.mass, s.pos, s.original_ids, ids0, pos0)
        dn = np.linalg.norm(disp, axis=1)
        ke = _an.kinetic_energy(s.mass, s.inertia, s.quat, s.vel, s.angvel)
        largest = _an.largest_descendants(s.original_ids, s.mass, ids0)
        euler = np.full((ids0.size, 3), np.nan)
        lquat = np.full((ids0.size, 4), np.nan)
        lid = np.full(ids0.size, -1, dtype=np.int64)
        lfrac = np.zeros(ids0.size)
        for o, k in enumerate(largest.tolist()):
            if k < 0:
                continue
            lid[o] = s.ids[k]
            lquat[o] = s.quat[k]
            lfrac[o] = s.mass[k] / m0[o]
            euler[o] = _an.euler_angles(self._material_now[int(s.ids[k])])
        gg = ~s.contact_wall
        mag = np.linalg.norm(s.contact_force[gg], axis=1)
        self._series.append({
            "step": [s.step], "time": [s.time], "top_displacement": [top_disp],
            "top_force": [top_f], "bottom_force": [bot_f], "top_force_vec": [top_vec], "bottom_force_vec": [bot_vec],
            "wall_pos": [s.wall_pos], "wall_force": [s.wall_force],
            "grain_count": [g - int(s.fine.sum())], "fine_body_count": [int(s.fine.sum())],
            "mass_total": [float(s.mass.sum())],
            "mass_fraction_min": [mf.min], "mass_fraction_mean": [mf.mean], "mass_fraction_max": [mf.max],
            "mass_share_min": [share.min], "mass_share_mean": [share.mean], "mass_share_max": [share.max],
            "mean_displacement": [float(np.nanmean(dn)) if np.isfinite(dn).any() else math.nan],
            "original_displacement": [disp],
            "kinetic_energy": [ke.total], "kinetic_energy_translational": [ke.translational],
            "kinetic_energy_rotational": [ke.rotational],
            "euler": [euler], "largest_id": [lid], "largest_quat": [lquat], "largest_mass_fraction": [lfrac],
            "mean_contact_force": [float(mag.mean()) if mag.size else 0.0],
            "max_contact_force": [float(mag.max()) if mag.size else 0.0],
            "n_contacts": [int(gg.sum())], "n_wall_contacts": [int(c - gg.sum())],
            "grain_offset": [grain_offset], "contact_offset": [contact_offset], "contact_count": [c],
            "dt": [s.dt], "dt_min": [s.dt_min], "dt_max": [s.dt_max],
        } | self._fines_energy_columns(s, float(m0.sum())))
        self._file.flush()

    def _fines_energy_columns(self, s, m0):
        passing, br = self._grading_row(s)
        ids0 = self._originals[0]
        row = {
            "fines_mass": [s.fines_mass], "fines_volume": [s.fines_volume], "fines_momentum": [s.fines_momentum],
            "fines_mass_original": [np.array([s.fines_by_original.get(int(o), 0.0) for o in ids0])],
            "mass_balance": [(float(s.mass.sum()) + s.fines_mass - m0) / m0],
            "grading_passing": [passing], "relative_breakage": [br],
        }
        energy = {} if s.energy is None else s.energy
        for name in _an.ENERGY_TERMS:
            row[f"energy_{name}"] = [energy.get(name, math.nan)]
        if s.energy is not None and all(k in energy for k in _an.ENERGY_TERMS):
            row["energy_residual"] = [_an.EnergyAccount(**energy).residual]
        else:
            row["energy_residual"] = [math.nan]
        return row

    def _write_shapes(self, s, particles, descriptors):
        new = [k for k, gid in enumerate(s.ids.tolist()) if gid not in self._shape_done]
        if not new:
            return
        rows = {name: [] for name in _SHAPE_COLUMNS}
        for k in new:
            gid = int(s.ids[k])
            d = self._descriptors(gid, particles, descriptors)
            rows["id"].append(gid)
            rows["step"].append(s.step)
            rows["original_id"].append(s.original_ids[k])
            rows["parent_id"].append(s.parent_ids[k])
            rows["generation"].append(s.generation[k])
            rows["mass"].append(s.mass[k])
            for name in SHAPE_FIELDS:
                rows[name].append(float(d.get(name, math.nan)))
            for name in ("principal_axes", "box_sides"):
                rows[name].append(np.asarray(d.get(name, (math.nan,) * 3), dtype=np.float64).reshape(3))
            vol = d.get("volume", math.nan)
            rows["equivalent_diameter"].append((6.0 * vol / math.pi) ** (1.0 / 3.0) if vol > 0 else math.nan)
            self._shape_done.add(gid)
        self._shapes.append(rows)

    def _descriptors(self, gid, particles, descriptors):
        if descriptors is not None and gid in descriptors:
            d = descriptors[gid]
            return d.as_dict() if hasattr(d, "as_dict") else dict(d)
        p = None if particles is None else particles.get(gid)
        if p is None:
            raise ValueError(
                f"no particle for grain id {gid}: pass particles={{id: ImageParticle}} (or descriptors) to record()"
            )
        try:
            from ..particles import shape
        except ImportError:  # shape module not available: the volume at least
            return {"volume": float(p.volume)}
        try:
            return shape.describe(p.mask, p.voxel_size).as_dict()
        except ValueError as exc:  # e.g. a piece too small to mesh
            log.warning("shape descriptors of grain %d failed (%s); stored as NaN", gid, exc)
            return {"volume": float(p.volume)}

    def _mesh(self, gid, original_id, particles):
        """Body-frame surface of grain ``gid`` and its per-triangle fracture flags (cached per id)."""
        p = None if particles is None else particles.get(gid)
        if p is None:
            raise ValueError(f"no particle for grain id {gid}: VTK frames need particles={{id: ImageParticle}}")
        cached = self._meshes.get(gid)
        if cached is None or cached[0] is not p:
            verts, faces = p.surface_mesh(frame="body")
            verts = np.asarray(verts, dtype=np.float64)
            faces = np.asarray(faces, dtype=np.int64)
            cached = (p, verts, faces, self._fracture_flags(p, gid, original_id, verts, faces))
            self._meshes[gid] = cached
        return cached[1], cached[2], cached[3]

    def _fracture_flags(self, p, gid, original_id, verts, faces):
        """1 for the triangles of a fragment whose centre lies more than a voxel inside its original grain.

        Strategy: every fragment is built on its original grain's grid frame (the
        parent's, recursively), so a face centre in the fragment's grid frame is a point
        of the original's field; that field is kept (float32) from the original's first
        frame and read by trilinear interpolation.
        """
        from scipy import ndimage

        flags = np.zeros(faces.shape[0], dtype=np.int64)
        if gid == original_id:
            if gid not in self._deep:
                self._deep[gid] = (np.asarray(p.field, dtype=np.float32), np.asarray(p.field_origin), p.voxel_size)
            return flags
        deep = self._deep.get(int(original_id))
        if deep is None or deep[2] != p.voxel_size or faces.shape[0] == 0:
            return flags  # the original was never seen (e.g. the first frame already had fragments)
        field, origin, h = deep
        coords = ((p.body_to_grid(verts[faces].mean(axis=1)) - origin) / h).T
        depth = ndimage.map_coordinates(field, coords, order=1, mode="constant", cval=-1.0)
        flags[depth > h] = 1
        return flags

    def _domain_box(self, s, particles):
        if self._box is None:
            r = np.array([particles[gid].bounding_radius for gid in s.ids.tolist()]) if s.n_grains else np.zeros(0)
            pts = [s.pos - r[:, None], s.pos + r[:, None], s.wall_pos]
            allp = np.concatenate([p for p in pts if p.size])
            lo, hi = allp.min(axis=0), allp.max(axis=0)
            pad = 0.05 * max(float(np.max(hi - lo)), 1e-12)
            self._box = np.array([lo - pad, hi + pad])
        return self._box

    def _write_vtk(self, s, particles):
        import meshio

        vtk_dir = self.out_dir / "vtk"
        vtk_dir.mkdir(exist_ok=True)
        rot = _an.quat_to_matrix(s.quat) if s.n_grains else np.zeros((0, 3, 3))
        points, tris, pvel = [], [], []
        cd = {k: [] for k in ("body_id", "parent_id", "generation", "original_id", "kind", "fracture")}
        cvel, cang = [], []
        n_pts = 0
        for k, gid in enumerate(s.ids.tolist()):
            verts, faces, fracture = self._mesh(gid, int(s.original_ids[k]), particles)
            world = s.pos[k] + verts @ rot[k].T
            points.append(world)
            tris.append(faces + n_pts)
            n_pts += world.shape[0]
            pvel.append(s.vel[k] + np.cross(s.angvel[k], world - s.pos[k]))
            nf = faces.shape[0]
            for name, v in (("body_id", gid), ("parent_id", s.parent_ids[k]), ("generation", s.generation[k]),
                            ("original_id", s.original_ids[k]), ("kind", 2 if s.fine[k] else 0)):
                cd[name].append(np.full(nf, v, dtype=np.int64))
            cd["fracture"].append(fracture)
            cvel.append(np.broadcast_to(s.vel[k], (nf, 3)))
            cang.append(np.broadcast_to(s.angvel[k], (nf, 3)))
        cells = []
        blocks = []  # per-block cell data
        if tris:
            cells.append(("triangle", np.concatenate(tris)))
            blocks.append({name: np.concatenate(v) for name, v in cd.items()}
                          | {"velocity": np.concatenate(cvel), "angular_velocity": np.concatenate(cang)})
        if s.wall_ids.size:
            box = self._domain_box(s, particles)
            quads = []
            for w in range(s.wall_ids.size):
                corners = _wall_quad(s.wall_pos[w], s.wall_normal[w], box)
                points.append(corners)
                pvel.append(np.broadcast_to(s.wall_vel[w], (4, 3)))
                quads.append(n_pts + np.arange(4))
                n_pts += 4
            nw = s.wall_ids.size
            cells.append(("quad", np.array(quads, dtype=np.int64)))
            blocks.append({
                "body_id": s.wall_ids.astype(np.int64), "parent_id": np.full(nw, -1, dtype=np.int64),
                "generation": np.zeros(nw, dtype=np.int64), "original_id": np.full(nw, -1, dtype=np.int64),
                "kind": np.ones(nw, dtype=np.int64), "fracture": np.zeros(nw, dtype=np.int64),
                "velocity": s.wall_vel.copy(),
                "angular_velocity": np.zeros((nw, 3)),
            })
        if not cells:
            log.warning("step %d: nothing to write to VTK (no grain, no wall)", s.step)
            return
        mesh = meshio.Mesh(
            points=np.ascontiguousarray(np.concatenate(points), dtype=np.float64),
            cells=cells,
            point_data={"velocity": np.ascontiguousarray(np.concatenate(pvel), dtype=np.float64)},
            cell_data={name: [np.ascontiguousarray(b[name]) for b in blocks] for name in blocks[0]},
        )
        name = f"grains_{len(self._frames):06d}.vtu"
        tmp = vtk_dir / (name + ".tmp")
        meshio.write(tmp, mesh, file_format="vtu", binary=True)
        _add_units(tmp, dict.fromkeys([*mesh.point_data, *blocks[0]]))
        os.replace(tmp, vtk_dir / name)
        self._frames.append((s.time, name))
        _write_pvd(vtk_dir / "grains.pvd", self._frames)
