"""Checkpoints: the whole state of a run in one HDF5 file, from which it resumes exactly (docs/design.md §7).

Contract: :func:`write_checkpoint` stores a *state* — a nested dict of plain values,
numpy arrays and :class:`~idem_yade.particles.particle.ImageParticle` objects, as
:meth:`idem_yade.runner.loop.Simulation.get_state` builds it — atomically (a temporary
file beside the target, then a rename), and :func:`read_checkpoint` gives it back, so a
resumed run continues bit for bit as if it had not stopped (in YADE the time column
to round-off: ``O.time`` cannot be set, so it is kept as an offset). A
:class:`Checkpointer` decides when (every so many steps, every so many seconds of
wall time, and at SIGINT or SIGTERM) and writes. Nothing here knows which engine ran.

The file, ``<out>/checkpoint.h5`` (h5py reads it; every group and dataset carries a
``kind`` attribute saying how it decodes):

Root attributes
    ``format`` = ``"idem_yade.checkpoint"``, ``format_version`` (:data:`FORMAT_VERSION`),
    ``step`` (int), ``time`` (s), ``engine`` (``"standalone"`` or ``"yade"``).
``run`` (group)
    What the run was started with: ``experiment``, ``setup`` (every parameter of the
    experiment setup, SI), ``engine``, ``out_dir`` (the target folder), ``n_steps``,
    ``vtk``, ``checkpoint_every`` (steps), ``checkpoint_seconds``, ``engine_options``
    (e.g. ``allow_large_dt``), ``keep_partial``.
``simulation`` (group)
    The loop of :class:`~idem_yade.runner.loop.Simulation`: ``start_step``,
    ``end_step``, ``check_every``, ``output_every``, ``n_events`` (breakages so far),
    ``unresolved`` (ids of grains too small to split), ``top_start`` ((3,) m),
    ``config`` (the :class:`~idem_yade.breakage.breaker.BreakageConfig` fields, or
    ``none``).
``host`` (group)
    ``kind`` (``"standalone"``/``"yade"``), ``step``, ``time`` (s), ``dt`` (s, the
    time step in force), and:

    - ``bodies``: a list (``0``, ``1``, … in row order), each a group with ``id``,
      ``pos`` (3, m, world), ``quat`` (4, (w, x, y, z), body → world), ``vel`` (3,
      m/s), ``angvel`` (3, rad/s, world), ``angmom`` (3, kg·m²/s, world), ``meta``
      (parent, generation, original, strength in Pa, …) and ``particle`` (below);
    - ``walls``: a list, each with ``id``, ``point`` (3, m), ``normal`` (3, unit,
      towards the grains), ``velocity`` (3, m/s), ``initial_point`` (3, m);
    - standalone: ``scene`` (``gravity`` m/s², ``damping``, ``material``, ``next_id``,
      ``retired`` ids) and ``engine`` (the live arrays of
      :class:`~idem_yade.mechanics.integrator.Engine`: ``pos``, ``quat``, ``vel``,
      ``angvel``, ``angmom``, ``wall_pos``, ``wall_vel``, ``wall_force`` and its other
      state, under their attribute names);
    - YADE: ``next_id`` (the id ``O.bodies`` gives next), ``iter_offset``,
      ``time_offset``, ``top_start``;
    - ``model``: the :class:`~idem_yade.mechanics.contact.ContactModel`'s state
      (:meth:`~idem_yade.mechanics.contact.ContactModel.get_state`): the tangential
      spring histories per (pair, node) (``_hist``, and the live ``_histbuf`` with its
      ``_stamp``), the candidate-pair list (``_pairs``, ``_keys``), the temporal
      culling bounds (``_travel``, ``_recheck``) and the reference states of the
      Verlet list (``_ref_pos``, ``_ref_quat``, ``_ref_wall``), the step counter, under
      their attribute names. These are private: for resuming, not for analysis.
``recorder`` (group)
    The :class:`~idem_yade.results.output.Recorder`'s state: the number of rows of each
    table of ``timeseries.h5`` when the checkpoint was taken (``tables``; rows written
    after it are cut off on resume), the last written steps, the material rotations
    behind the ``euler`` column, the grains whose shapes are done, the VTK frames.
``random`` (group)
    ``numpy_global`` (the legacy ``numpy.random`` state) and ``generators`` (the
    ``bit_generator.state`` of every generator registered in
    :attr:`~idem_yade.runner.loop.Simulation.rngs`).
``fines`` (group)
    The fines record of the run (mass lost below the resolution in comminution), or
    ``none`` while the run keeps none: the slot exists so that it is saved with the rest.

An ``ImageParticle`` group (``kind = "ImageParticle"``) holds every attribute of the
particle by name (``voxel_size`` m, ``density`` kg/m³, ``mask`` the padded bool grid,
``nodes``/``normals`` (N, 3) body frame, ``centroid``, ``inertia``, ``axes``,
``field_origin``, …) except the field, which is rebuilt from the mask exactly as
:meth:`~idem_yade.particles.particle.ImageParticle.from_mask` built it and checked
against the stored ``field_sha256``; with ``fields=True`` the field is stored too
(``field``, float64, m).

Generic values: ``kind`` is ``int``, ``float``, ``bool``, ``str``, ``bigint`` (an
integer beyond 64 bits, as text), ``none``, ``ndarray`` (a dataset), ``dict`` (members
by key), ``map`` (``keys`` and ``values`` lists, for non-text keys), ``list``/``tuple``/
``set`` (members ``0``, ``1``, …, or one dataset with ``packed`` = ``scalars``,
``tuples`` (rows of an int array) or ``arrays`` (stacked along axis 0)),
``dataclass`` (a frozen dataclass of the package, by ``class`` name) and ``object``
(a small object of the package, such as the time-step rule, by ``class`` name with its
attributes).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib
import logging
import math
import os
import signal
import threading
import time as _time
from pathlib import Path

import numpy as np

from ..particles import field as _field
from ..particles.particle import ImageParticle
from ._oserrors import WriteError, abandon, install_quiet_hook, write_error
from .output import _reached, staging_dir

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "CHECKPOINT_NAME",
    "Checkpointer",
    "ProgressFile",
    "RunInterrupted",
    "write_checkpoint",
    "read_checkpoint",
    "find_checkpoint",
    "particle_state",
    "particle_from_state",
]

log = logging.getLogger(__name__)

FORMAT = "idem_yade.checkpoint"
#: Version of the checkpoint layout; a file of another version is refused.
FORMAT_VERSION = 1
#: File name of the checkpoint in a run's output folder.
CHECKPOINT_NAME = "checkpoint.h5"

_GZIP_FROM = 4096  # elements: larger arrays are compressed


# ---------------------------------------------------------------------------------------
# generic values ↔ HDF5
# ---------------------------------------------------------------------------------------

def _is_int(v):
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _pack(items):
    """One array for a homogeneous list (numbers, int tuples of one length, arrays of one shape), or None."""
    if not items:
        return None, None
    if all(type(v) is bool for v in items):
        return np.array(items, dtype=bool), "scalars"
    if all(type(v) is int for v in items) and all(-2**63 <= v < 2**63 for v in items):
        return np.array(items, dtype=np.int64), "scalars"
    if all(type(v) is float for v in items):
        return np.array(items, dtype=np.float64), "scalars"
    if all(type(v) is tuple for v in items):
        n = len(items[0])
        if n and all(len(v) == n and all(type(x) is int for x in v) for v in items):
            return np.array(items, dtype=np.int64).reshape(len(items), n), "tuples"
    if all(isinstance(v, np.ndarray) for v in items):
        a0 = items[0]
        if a0.dtype.kind in "biuf" and all(v.shape == a0.shape and v.dtype == a0.dtype for v in items):
            return np.stack(items), "arrays"
    return None, None


def _dataset(parent, name, data, kind):
    data = np.asarray(data)
    kw = {"compression": "gzip", "compression_opts": 4} if data.size >= _GZIP_FROM and data.ndim else {}
    d = parent.create_dataset(name, data=data, **kw)
    d.attrs["kind"] = kind
    return d


def _put(parent, name, value, *, fields=False):
    """Store ``value`` as member ``name`` of the h5py group ``parent`` (see the module docstring)."""
    import h5py

    if isinstance(value, ImageParticle):
        g = parent.create_group(name)
        g.attrs["kind"] = "ImageParticle"
        for key, v in particle_state(value, fields=fields).items():
            _put(g, key, v)
    elif isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise TypeError(f"cannot store an array of dtype {value.dtype} in a checkpoint (at {parent.name}/{name})")
        _dataset(parent, name, value, "ndarray")
    elif value is None:
        parent.create_group(name).attrs["kind"] = "none"
    elif isinstance(value, (bool, np.bool_)):
        _dataset(parent, name, np.bool_(value), "bool")
    elif _is_int(value):
        v = int(value)
        if -2**63 <= v < 2**63:
            _dataset(parent, name, np.int64(v), "int")
        else:
            parent.create_dataset(name, data=str(v), dtype=h5py.string_dtype()).attrs["kind"] = "bigint"
    elif isinstance(value, (float, np.floating)):
        _dataset(parent, name, np.float64(value), "float")
    elif isinstance(value, str):
        parent.create_dataset(name, data=value, dtype=h5py.string_dtype()).attrs["kind"] = "str"
    elif isinstance(value, dict):
        g = parent.create_group(name)
        if all(isinstance(k, str) and k and "/" not in k and k not in (".", "..") for k in value):
            g.attrs["kind"] = "dict"
            for k, v in value.items():
                _put(g, k, v, fields=fields)
        else:
            g.attrs["kind"] = "map"
            _put(g, "keys", list(value.keys()), fields=fields)
            _put(g, "values", list(value.values()), fields=fields)
    elif isinstance(value, (list, tuple, set, frozenset)):
        kind = "set" if isinstance(value, (set, frozenset)) else type(value).__name__ if type(value) in (list, tuple) else "list"
        items = sorted(value) if kind == "set" else list(value)
        data, packed = _pack(items)
        if data is not None:
            _dataset(parent, name, data, kind).attrs["packed"] = packed
        else:
            g = parent.create_group(name)
            g.attrs["kind"] = kind
            g.attrs["n"] = len(items)
            for k, v in enumerate(items):
                _put(g, str(k), v, fields=fields)
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        cls = type(value)
        if not cls.__module__.startswith("idem_yade."):
            raise TypeError(f"cannot store a {cls.__module__}.{cls.__qualname__} in a checkpoint (at {parent.name}/{name})")
        g = parent.create_group(name)
        g.attrs["kind"] = "dataclass"
        g.attrs["class"] = f"{cls.__module__}:{cls.__qualname__}"
        for f in dataclasses.fields(value):
            _put(g, f.name, getattr(value, f.name), fields=fields)
    elif type(value).__module__.startswith("idem_yade.") and _attributes(value) is not None:
        # a small object of the package's (e.g. mechanics.timestep.TimeStep): its attributes by name
        cls = type(value)
        g = parent.create_group(name)
        g.attrs["kind"] = "object"
        g.attrs["class"] = f"{cls.__module__}:{cls.__qualname__}"
        for k, v in _attributes(value).items():
            _put(g, k, v, fields=fields)
    else:
        raise TypeError(f"cannot store a {type(value).__name__} in a checkpoint (at {parent.name}/{name}): "
                        "give the object get_state()/set_state() over plain values and arrays")


def _attributes(obj):
    """``{name: value}`` of an object's ``__slots__`` (every class in its MRO) and ``__dict__``, or None."""
    out = {}
    for cls in type(obj).__mro__:
        for slot in getattr(cls, "__slots__", ()):
            if slot not in ("__dict__", "__weakref__") and hasattr(obj, slot):
                out[slot] = getattr(obj, slot)
    out.update(getattr(obj, "__dict__", {}))
    return out if out or hasattr(type(obj), "__slots__") else None


#: modules that moved (issue 25), so that a checkpoint written before the move still reads
_MOVED_MODULES = {"idem_yade.simulation": "idem_yade.runner.loop", "idem_yade.loading": "idem_yade.experiments.loading"}


def _class(node):
    path = node.attrs["class"]
    path = path.decode() if isinstance(path, bytes) else path
    module, _, qual = path.partition(":")
    if not module.startswith("idem_yade."):
        raise ValueError(f"checkpoint names a class outside idem_yade ({path!r}) at {node.name}")
    cls = importlib.import_module(_MOVED_MODULES.get(module, module))
    for part in qual.split("."):
        cls = getattr(cls, part)
    return cls


def _get(node):
    """The value stored by :func:`_put` at an h5py group or dataset."""
    kind = node.attrs.get("kind")
    if isinstance(kind, bytes):
        kind = kind.decode()
    if kind == "ImageParticle":
        return particle_from_state({k: _get(v) for k, v in node.items()}, where=node.name)
    if kind == "ndarray":
        return node[()]
    if kind == "none":
        return None
    if kind == "bool":
        return bool(node[()])
    if kind == "int":
        return int(node[()])
    if kind == "float":
        return float(node[()])
    if kind in ("str", "bigint"):
        text = node.asstr()[()]
        return int(text) if kind == "bigint" else text
    if kind == "dict":
        return {k: _get(v) for k, v in node.items()}
    if kind == "map":
        return dict(zip(_get(node["keys"]), _get(node["values"])))
    if kind in ("list", "tuple", "set"):
        if "packed" in node.attrs:
            a = node[()]
            packed = node.attrs["packed"]
            packed = packed.decode() if isinstance(packed, bytes) else packed
            if packed == "scalars":
                items = a.tolist()
            elif packed == "tuples":
                items = [tuple(r) for r in a.tolist()]
            else:
                items = [np.array(r) for r in a]
        else:
            items = [_get(node[str(k)]) for k in range(int(node.attrs["n"]))]
        return {"list": list, "tuple": tuple, "set": set}[kind](items)
    if kind == "dataclass":
        return _class(node)(**{k: _get(v) for k, v in node.items()})
    if kind == "object":
        obj = object.__new__(_class(node))
        for k, v in node.items():
            object.__setattr__(obj, k, _get(v))
        return obj
    raise ValueError(f"unknown kind {kind!r} at {node.name}")


# ---------------------------------------------------------------------------------------
# particles
# ---------------------------------------------------------------------------------------

def _field_hash(field):
    return hashlib.sha256(np.ascontiguousarray(field, dtype=np.float64).tobytes()).hexdigest()


def particle_state(particle, *, fields=False):
    """Every attribute of an :class:`ImageParticle` by name, the field replaced by its hash (or kept with ``fields``)."""
    out = {}
    for name in type(particle).__slots__:
        if name == "field":
            continue
        v = getattr(particle, name)
        out[name] = np.array(v) if isinstance(v, np.ndarray) else v
    out["field_sha256"] = _field_hash(particle.field)
    if fields or getattr(particle, "bounded", False):  # a fragment's field is bounded by its parent's: kept
        out["field"] = np.array(particle.field)
    return out


def particle_from_state(state, *, where="particle"):
    """The :class:`ImageParticle` of :func:`particle_state`, bit for bit.

    The field is the stored one, or rebuilt from the mask as
    :meth:`ImageParticle.from_mask` built it (signed distance of the unpadded mask, then
    the Gaussian of the sigma used); either way it must hash to ``field_sha256``, or a
    ValueError says the checkpoint does not rebuild here (another numpy/scipy).
    """
    state = dict(state)
    want = state.pop("field_sha256")
    stored = state.pop("field", None)
    p = object.__new__(ImageParticle)
    state.setdefault("bounded", False)  # (checkpoints from before fragments' fields were bounded)
    for name in ImageParticle.__slots__:
        if name == "field":
            continue
        if name not in state:
            raise ValueError(f"checkpoint particle at {where} lacks {name!r}")
        v = state[name]
        object.__setattr__(p, name, v)
    if stored is None:
        pad = int(p.pad)
        inner = np.ascontiguousarray(p.mask[pad:-pad, pad:-pad, pad:-pad])
        raw = _field.signed_distance(inner, p.voxel_size, pad=pad)
        stored = _field.smooth(raw, p.smoothing, curvature_correction=p.curvature_correction, voxel_size=p.voxel_size)
    if _field_hash(stored) != want:
        raise ValueError(
            f"the field of the checkpoint particle at {where} does not rebuild bit for bit from its mask here "
            "(another numpy/scipy than the run's?); resume on the machine that wrote it, or write checkpoints "
            "with fields=True"
        )
    object.__setattr__(p, "field", stored)
    for name in ("mask", "field", "field_origin", "origin", "centroid", "inertia", "axes", "nodes", "normals"):
        getattr(p, name).flags.writeable = False
    return p


# ---------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------

def write_checkpoint(path, state, *, fields=False):
    """Write ``state`` (a dict of named parts, see the module docstring) to ``path`` atomically; returns the path.

    The file is written beside the target as ``<name>.tmp``, flushed to disk, then
    renamed over the target: a run killed while writing keeps its previous checkpoint.
    ``fields=True`` also stores every particle's field (larger; needed only to resume
    on a machine whose numpy/scipy rebuild fields differently).
    """
    import h5py

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    install_quiet_hook()
    try:
        f = h5py.File(tmp, "w")
    except OSError as exc:
        raise (write_error(exc, tmp) or exc) from None
    try:
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        host = state.get("host") or {}
        f.attrs["step"] = int(host.get("step", -1))
        f.attrs["time"] = float(host.get("time", math.nan))
        f.attrs["engine"] = str((state.get("run") or {}).get("engine", host.get("kind", "")))
        for key, value in state.items():
            _put(f, key, value, fields=fields)
        f.flush()
        os.fsync(f.id.get_vfd_handle())
        f.close()
    except BaseException as exc:
        err = write_error(exc, tmp) if isinstance(exc, (OSError, RuntimeError)) else None
        if err is not None:
            abandon(f)  # HDF5 cannot close a file whose write failed: never touch it again
        else:
            with contextlib.suppress(Exception):
                f.close()
        tmp.unlink(missing_ok=True)
        if err is None:
            raise
        raise WriteError(path, f"{err.reason} (the previous checkpoint, if any, is kept)", err.errno) from None
    os.replace(tmp, path)
    return path


def read_checkpoint(path):
    """The state written by :func:`write_checkpoint`; ValueError naming the file if it is not one, or is damaged."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"checkpoint {path} cannot be read as HDF5 ({exc}); it is damaged or not a checkpoint") from None
    with f:
        fmt = f.attrs.get("format")
        fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        if fmt != FORMAT:
            raise ValueError(f"{path} is not an idem_yade checkpoint (format attribute {fmt!r})")
        version = int(f.attrs.get("format_version", -1))
        if version != FORMAT_VERSION:
            raise ValueError(f"checkpoint {path} has format version {version}; this idem_yade reads {FORMAT_VERSION}")
        try:
            return {k: _get(v) for k, v in f.items()}
        except (KeyError, OSError) as exc:
            raise ValueError(f"checkpoint {path} is damaged: {exc}") from None


class ProgressFile:
    """A work's progress kept in one checkpoint file (``read()``, ``write(state)``, ``remove()``), e.g. a packing's.

    ``write`` is atomic (:func:`write_checkpoint`, the particles' fields included, so
    grains whose fields were computed rather than built from their masks come back bit
    for bit); ``read`` gives None when the file does not exist, and a damaged one is an
    error naming it.
    """

    def __init__(self, path):
        self.path = Path(path)

    def __str__(self):
        return str(self.path)

    def read(self):
        return read_checkpoint(self.path) if self.path.is_file() else None

    def write(self, state):
        write_checkpoint(self.path, state, fields=True)

    def remove(self):
        self.path.unlink(missing_ok=True)


def find_checkpoint(out_dir):
    """The checkpoint to resume ``out_dir`` from: that of a pending overwrite (``.<name>.partial`` beside it) first.

    Returns ``(checkpoint path, folder the run writes into)``; FileNotFoundError says
    where it looked.
    """
    out = Path(out_dir)
    staged = staging_dir(out)
    for folder in (staged, out):
        p = folder / CHECKPOINT_NAME
        if p.is_file():
            return p, folder
    raise FileNotFoundError(
        f"no {CHECKPOINT_NAME} in {out} or {staged}: the run wrote no checkpoint (checkpoints are written "
        "every --checkpoint-every steps, every --checkpoint-seconds, and at Ctrl-C or SIGTERM)"
    )


# ---------------------------------------------------------------------------------------
# when to write, and interruptions
# ---------------------------------------------------------------------------------------

class RunInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT or SIGTERM after writing its checkpoint (a KeyboardInterrupt).

    Attributes
    ----------
    signum : int
    step : int
        The step of the checkpoint.
    path : pathlib.Path
        The checkpoint written.
    """

    def __init__(self, signum, step, path):
        self.signum = int(signum)
        self.step = int(step)
        self.path = Path(path)
        name = signal.Signals(self.signum).name if self.signum in set(signal.Signals) else str(signum)
        super().__init__(f"interrupted by {name} at step {self.step:,}; checkpoint written to {self.path}")

    @property
    def exit_code(self):
        """The shell's code for a process ended by this signal: 128 + signum (130 for SIGINT)."""
        return 128 + self.signum


class Checkpointer:
    """When and where a run writes its checkpoints.

    Parameters
    ----------
    path : str or Path
        The checkpoint file (``<out>/checkpoint.h5``).
    every_steps : int or None, keyword-only
        Write when at least this many steps have passed since the last checkpoint (at
        the next breakage check or output step, so the run's steps are not cut
        differently); None: not by steps.
    every_seconds : float or None
        Write when at least this much wall time has passed (default 600 s); None: not
        by time.
    every_time : float or None, keyword-only
        Write when at least this much simulated time has passed, s (the interval in time,
        DESIGN.md §4; at the next check or output, as ``every_steps``); None: not so.
    on_write : callable(step, path) or None
        Called after each checkpoint is written.
    fields : bool
        Store the particles' fields too (see :func:`write_checkpoint`).

    A run also writes one when it receives SIGINT (Ctrl-C) or SIGTERM, then stops with
    :class:`RunInterrupted`; a second Ctrl-C stops it at once (KeyboardInterrupt).
    """

    def __init__(self, path, *, every_steps=None, every_seconds=600.0, on_write=None, fields=False, every_time=None):
        self.path = Path(path)
        if every_time is not None:
            t = every_time
            if isinstance(t, bool) or not isinstance(t, (int, float, np.integer, np.floating)) \
                    or not (math.isfinite(float(t)) and float(t) > 0.0):
                raise ValueError(f"checkpoint_interval must be a finite simulated time > 0 s, got {every_time!r}")
            every_time = float(t)
        self.every_time = every_time
        self.last_sim_time = None
        if every_steps is not None:
            if isinstance(every_steps, bool) or not _is_int(every_steps) or every_steps < 1:
                raise ValueError(f"checkpoint_every must be a whole number of steps >= 1, got {every_steps!r}")
            every_steps = int(every_steps)
        if every_seconds is not None:
            s = float(every_seconds)
            if not (math.isfinite(s) and s > 0.0):
                raise ValueError(f"checkpoint_seconds must be a finite time > 0 s, got {every_seconds!r}")
            every_seconds = s
        self.every_steps = every_steps
        self.every_seconds = every_seconds
        self.on_write = on_write
        self.fields = bool(fields)
        self.requested = None  # signal number received
        self.last_step = None
        self.last_time = _time.monotonic()
        self.n_written = 0

    def start(self, step, time=None):
        """Count from ``step`` and the simulated ``time`` (s) (the run's first, or the resumed one)."""
        self.last_step = int(step)
        self.last_sim_time = None if time is None else float(time)
        self.last_time = _time.monotonic()

    def due(self, step, time=None):
        """Whether a checkpoint is due at ``step`` and simulated ``time`` (s): a signal, the step count,
        the simulated time or the wall time."""
        if self.requested is not None:
            return True
        if self.every_steps is not None and (self.last_step is None or step - self.last_step >= self.every_steps):
            return True
        if self.every_time is not None and time is not None and (
                self.last_sim_time is None or _reached(time, self.last_sim_time + self.every_time)):
            return True
        return self.every_seconds is not None and _time.monotonic() - self.last_time >= self.every_seconds

    def write(self, state, step, time=None):
        """Write ``state`` at ``step`` (simulated ``time``, s); returns the path."""
        t = _time.perf_counter()
        write_checkpoint(self.path, state, fields=self.fields)
        self.last_step = int(step)
        if time is not None:
            self.last_sim_time = float(time)
        self.last_time = _time.monotonic()
        self.n_written += 1
        log.info("checkpoint at step %d written to %s in %.2f s", step, self.path, _time.perf_counter() - t)
        if self.on_write is not None:
            self.on_write(int(step), self.path)
        return self.path

    @contextlib.contextmanager
    def signals(self):
        """Catch SIGINT and SIGTERM for the duration (main thread only): they set :attr:`requested`."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return

        def handler(signum, frame):
            if self.requested is not None and signum == signal.SIGINT:
                raise KeyboardInterrupt  # a second Ctrl-C: stop now
            self.requested = signum
            log.warning("%s received: writing a checkpoint at the next check or output step, then stopping",
                        signal.Signals(signum).name)

        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in old:
            signal.signal(s, handler)
        try:
            yield self
        finally:
            for s, h in old.items():
                signal.signal(s, h)
