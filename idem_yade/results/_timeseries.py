"""The time series' definitions: the :class:`Snapshot` an engine hands over, the HDF5 tables and their columns.

Contract: private to :mod:`idem_yade.results.output`, which re-exports the public names
(import them from there) and whose :class:`~idem_yade.results.output.Recorder` writes
them; the layout of ``timeseries.h5`` is described in that module's docstring. Units are
SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import analysis as _an
from .analysis import SHAPE_FIELDS


#: Version of the layout of ``timeseries.h5``. 2: the shape descriptors by the paper's
#: definitions (``elongation`` L/S, ``roughness`` A/V in 1/m, ``aspect_ratio`` >= 1; the
#: former L/I, area/hull area and min/max box side are ``elongation_li``,
#: ``hull_area_ratio`` and 1 / ``aspect_ratio``), ``mass_fraction_*`` per original grain
#: with ``mass_share_*`` beside them, and ``grains/mass_fraction``.
FORMAT_VERSION = 2

#: Euler convention of the ``series/euler`` column.
EULER_CONVENTION = "xyz-extrinsic: R = Rz(gamma) Ry(beta) Rx(alpha); material rotation since t = 0, rad"

#: File name of a run's checkpoint in its output folder (:mod:`idem_yade.results.checkpoint`).
CHECKPOINT_NAME = "checkpoint.h5"

#: Parameter names the plots read from ``params`` for their captions (SI units).
PARAM_KEYS = {
    "sigma_B": "characteristic strength sigma_0 of a grain of diameter d0, Pa (each grain's own: grains/strength)",
    "d0": "reference diameter d_0 of the size law sigma_B(d) = sigma_0 (d/d0)^(-3/m), m",
    "kn": "normal node stiffness K, N/m",
    "mu": "friction coefficient",
    "dt": "time step, s",
    "loading_rate": "top-wall speed, m/s",
    "domain": "[[xmin, ymin, zmin], [xmax, ymax, zmax]] box, m (for the wall quads)",
}


# ---------------------------------------------------------------------------
# the snapshot an engine hands over
# ---------------------------------------------------------------------------

def _arr(name, value, shape, dtype, n=None):
    """Convert ``value`` to ``dtype`` with shape ``(n,) + shape``; a ValueError names ``name``."""
    a = np.asarray(value, dtype=dtype)
    if a.ndim == 0 or a.shape[1:] != shape or (n is not None and a.shape[0] != n):
        want = ("N" if n is None else str(n),) + tuple(str(s) for s in shape)
        raise ValueError(f"Snapshot.{name} must have shape ({', '.join(want)}), got {a.shape}")
    if np.issubdtype(a.dtype, np.floating) and name not in ("strength",) and not np.all(np.isfinite(a)):
        raise ValueError(f"Snapshot.{name} has non-finite values")
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class Snapshot:
    """The state of a simulation at one step, as plain numpy arrays (SI, world frame).

    Arrays are converted (and made read-only) on construction; a wrong shape raises
    ``ValueError`` naming the field. G grains, O original grains, W walls, C contacts.

    Parameters
    ----------
    step : int
    time : float, s
    ids : (G,) int — body ids (never reused)
    original_ids : (G,) int — root ancestor (an original grain's own id)
    parent_ids : (G,) int — direct parent, -1 for originals
    generation : (G,) int — 0 for originals, parent's + 1 for fragments
    mass : (G,) kg
    inertia : (G, 3) kg·m² — principal moments (body frame)
    pos : (G, 3) m — centroid
    quat : (G, 4) — orientation (w, x, y, z), body → world
    vel : (G, 3) m/s
    angvel : (G, 3) rad/s, world frame
    strength : (G,) Pa or None — current σ_B of each grain (NaN if None)

    initial_ids : (O,) int — the original grains (None → taken from the first recorded
        snapshot, which must then hold only originals)
    initial_pos : (O, 3) m — their centroids at t = 0
    initial_mass : (O,) kg

    wall_ids : (W,) int — plane walls (all the wall fields None → no walls)
    wall_pos : (W, 3) m — a point of each plane
    wall_normal : (W, 3) — unit normal pointing into the domain
    wall_force : (W, 3) N — force the wall receives from the grains
    wall_vel : (W, 3) m/s or None (zeros)
    top_wall, bottom_wall : int or None — wall ids of the loading plates
    top_displacement : float or None — m, travel of the top wall into the domain since
        the start; None → from the top wall's positions (first recorded step = 0)

    contact_pairs : (C, 2) int — body ids (the contact fields None → no contacts); for grain-wall contacts the second is the wall
    contact_wall : (C,) bool — True for grain-wall contacts
    contact_force : (C, 3) N — force on the first body (the second gets its opposite)
    contact_point : (C, 3) m

    dt : float or None — s, the time step in force (None → NaN)
    dt_min, dt_max : float or None — s, the smallest and largest step since the previous
        snapshot (None → NaN)
    size : (G,) m or None — volume-equivalent diameter of each grain (for the grading; a fine
        body's is its chip's true size)
    fine : (G,) bool or None — which bodies are fine bodies (unbreakable, below the minimum
        fragment; None → none)
    min_size : float or None — m, the minimum fragment's diameter (the grading's finest
        class; the fines are below it)
    fines_mass : float — kg of fines so far (material that left as comminuted grains)
    fines_volume : float — m³
    fines_momentum : (3,) kg·m/s or None (zeros)
    fines_by_original : mapping or None — ``{original grain id: kg}`` of fines
    energy : mapping or None — the energy account terms
        (:data:`idem_yade.results.analysis.ENERGY_TERMS`), J
    """

    step: int
    time: float
    ids: np.ndarray
    original_ids: np.ndarray
    parent_ids: np.ndarray
    generation: np.ndarray
    mass: np.ndarray
    inertia: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    vel: np.ndarray
    angvel: np.ndarray
    strength: np.ndarray | None = None
    initial_ids: np.ndarray | None = None
    initial_pos: np.ndarray | None = None
    initial_mass: np.ndarray | None = None
    wall_ids: np.ndarray | None = None
    wall_pos: np.ndarray | None = None
    wall_normal: np.ndarray | None = None
    wall_force: np.ndarray | None = None
    wall_vel: np.ndarray | None = None
    top_wall: int | None = None
    bottom_wall: int | None = None
    top_displacement: float | None = None
    contact_pairs: np.ndarray | None = None
    contact_wall: np.ndarray | None = None
    contact_force: np.ndarray | None = None
    contact_point: np.ndarray | None = None
    size: np.ndarray | None = None
    fine: np.ndarray | None = None
    min_size: float | None = None
    fines_mass: float = 0.0
    fines_volume: float = 0.0
    fines_momentum: np.ndarray | None = None
    fines_by_original: dict | None = None
    energy: dict | None = None
    dt: float | None = None
    dt_min: float | None = None
    dt_max: float | None = None

    def __post_init__(self):
        s = object.__setattr__
        step = int(self.step)
        if step < 0:
            raise ValueError(f"Snapshot.step must be >= 0, got {self.step!r}")
        s(self, "step", step)
        t = float(self.time)
        if not math.isfinite(t):
            raise ValueError(f"Snapshot.time must be finite, got {self.time!r}")
        s(self, "time", t)
        ids = _arr("ids", self.ids, (), np.int64)
        g = ids.shape[0]
        if np.unique(ids).size != g:
            raise ValueError("Snapshot.ids has duplicates")
        s(self, "ids", ids)
        for name in ("original_ids", "parent_ids", "generation"):
            s(self, name, _arr(name, getattr(self, name), (), np.int64, g))
        s(self, "mass", _arr("mass", self.mass, (), np.float64, g))
        if np.any(self.mass <= 0.0):
            raise ValueError("Snapshot.mass must be > 0 for every grain")
        for name, width in (("inertia", 3), ("pos", 3), ("quat", 4), ("vel", 3), ("angvel", 3)):
            s(self, name, _arr(name, getattr(self, name), (width,), np.float64, g))
        strength = np.full(g, np.nan) if self.strength is None else self.strength
        s(self, "strength", _arr("strength", strength, (), np.float64, g))

        init = (self.initial_ids, self.initial_pos, self.initial_mass)
        if any(v is not None for v in init):
            if any(v is None for v in init):
                raise ValueError("Snapshot.initial_ids, initial_pos and initial_mass go together: give all or none")
            ids0 = _arr("initial_ids", self.initial_ids, (), np.int64)
            s(self, "initial_ids", ids0)
            s(self, "initial_pos", _arr("initial_pos", self.initial_pos, (3,), np.float64, ids0.size))
            s(self, "initial_mass", _arr("initial_mass", self.initial_mass, (), np.float64, ids0.size))

        if self.wall_ids is None:
            wids = np.zeros(0, dtype=np.int64)
            if any(getattr(self, k) is not None for k in ("wall_pos", "wall_normal", "wall_force")):
                raise ValueError("Snapshot.wall_pos/wall_normal/wall_force given without wall_ids")
        else:
            wids = self.wall_ids
        wids = _arr("wall_ids", wids, (), np.int64)
        w = wids.size
        s(self, "wall_ids", wids)
        for name in ("wall_pos", "wall_normal", "wall_force", "wall_vel"):
            v = getattr(self, name)
            if v is None:
                if name not in ("wall_vel",) and w:
                    raise ValueError(f"Snapshot.{name} is required with wall_ids")
                v = np.zeros((w, 3))
            s(self, name, _arr(name, v, (3,), np.float64, w))
        if w:
            norm = np.linalg.norm(self.wall_normal, axis=1)
            if np.any(np.abs(norm - 1.0) > 1e-6):
                raise ValueError(f"Snapshot.wall_normal must be unit vectors, got norms {norm.tolist()}")
        for name in ("top_wall", "bottom_wall"):
            v = getattr(self, name)
            if v is not None:
                v = int(v)
                if v not in set(wids.tolist()):
                    raise ValueError(f"Snapshot.{name} = {v} is not one of wall_ids {wids.tolist()}")
                s(self, name, v)
        if self.top_displacement is not None:
            s(self, "top_displacement", float(self.top_displacement))
        for name in ("dt", "dt_min", "dt_max"):
            v = getattr(self, name)
            v = math.nan if v is None else float(v)
            if not (math.isnan(v) or (math.isfinite(v) and v > 0.0)):
                raise ValueError(f"Snapshot.{name} must be a positive time in s (or None), got {getattr(self, name)!r}")
            s(self, name, v)

        if self.contact_pairs is None:
            if any(getattr(self, k) is not None for k in ("contact_wall", "contact_force", "contact_point")):
                raise ValueError("Snapshot.contact_wall/force/point given without contact_pairs")
            pairs = np.zeros((0, 2), dtype=np.int64)
        else:
            pairs = self.contact_pairs
        pairs = _arr("contact_pairs", pairs, (2,), np.int64)
        c = pairs.shape[0]
        s(self, "contact_pairs", pairs)
        for name, shape, dtype in (("contact_wall", (), bool), ("contact_force", (3,), np.float64),
                                   ("contact_point", (3,), np.float64)):
            v = getattr(self, name)
            if v is None:
                if c:
                    raise ValueError(f"Snapshot.{name} is required with contact_pairs")
                v = np.zeros((0,) + shape, dtype=dtype)
            s(self, name, _arr(name, v, shape, dtype, c))

        if self.size is not None:
            size = _arr("size", self.size, (), np.float64, g)
            if np.any(size <= 0.0):
                raise ValueError("Snapshot.size must be > 0 for every grain")
            s(self, "size", size)
        s(self, "fine", _arr("fine", np.zeros(g, dtype=bool) if self.fine is None else self.fine, (), bool, g))
        if self.min_size is not None:
            v = float(self.min_size)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"Snapshot.min_size must be a finite positive length (m), got {self.min_size!r}")
            s(self, "min_size", v)
        for name in ("fines_mass", "fines_volume"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"Snapshot.{name} must be finite and >= 0, got {getattr(self, name)!r}")
            s(self, name, v)
        mom = np.zeros(3) if self.fines_momentum is None else self.fines_momentum
        mom = np.asarray(mom, dtype=np.float64)
        if mom.shape != (3,) or not np.all(np.isfinite(mom)):
            raise ValueError(f"Snapshot.fines_momentum must be a finite 3-vector, got {mom.tolist()!r}")
        mom = mom.copy()
        mom.flags.writeable = False
        s(self, "fines_momentum", mom)
        by = {} if self.fines_by_original is None else self.fines_by_original
        by = {int(k): float(v) for k, v in by.items()}
        if any(not (math.isfinite(v) and v >= 0.0) for v in by.values()):
            raise ValueError(f"Snapshot.fines_by_original must map ids to masses >= 0 kg, got {by!r}")
        s(self, "fines_by_original", by)
        if self.energy is not None:
            unknown = set(self.energy) - set(_an.ENERGY_TERMS)
            if unknown:
                raise ValueError(f"Snapshot.energy has unknown terms {sorted(unknown)}; known: {_an.ENERGY_TERMS}")
            s(self, "energy", {k: float(v) for k, v in self.energy.items()})

    @property
    def n_grains(self):
        return int(self.ids.size)

    @property
    def n_contacts(self):
        return int(self.contact_pairs.shape[0])


# ---------------------------------------------------------------------------
# HDF5 tables
# ---------------------------------------------------------------------------

class _Table:
    """A group of equal-length resizable datasets, appended to row blocks at a time.

    ``units`` (``{column: unit}``; default :data:`UNITS` of the group's name) becomes each
    dataset's ``units`` attribute; a column without one is refused (ValueError).
    """

    def __init__(self, group, columns, chunk, units=None):
        import h5py

        units = UNITS.get(group.name.strip("/"), {}) if units is None else units
        missing = sorted(set(columns) - set(units))
        if missing:
            raise ValueError(f"table {group.name}: no units for columns {missing}")

        self.group = group
        self.n = 0
        self.columns = {}
        for name, (dtype, trail) in columns.items():
            if 0 in trail:  # e.g. no walls: HDF5 cannot chunk an empty fixed axis; leave the column out
                continue
            if dtype == "vlen_i8":
                dt = h5py.vlen_dtype(np.int64)
            elif dtype == "vlen_f8":
                dt = h5py.vlen_dtype(np.float64)
            elif dtype == "str":
                dt = h5py.string_dtype("utf-8")
            else:
                dt = np.dtype(dtype)
            kw = {}
            if name == "step":
                kw["fillvalue"] = -1
            elif dt.kind == "f":
                kw["fillvalue"] = np.nan
            d = group.create_dataset(name, shape=(0,) + trail, maxshape=(None,) + trail, dtype=dt,
                                     chunks=(chunk,) + trail, **kw)
            d.attrs["units"] = units[name]
            self.columns[name] = (dtype, trail)

    @classmethod
    def attach(cls, group, n):
        """The table of an existing group (a resumed run), cut to its first ``n`` rows."""
        import h5py

        self = object.__new__(cls)
        self.group = group
        self.columns = {}
        for name, d in group.items():
            if not isinstance(d, h5py.Dataset):
                continue
            base = h5py.check_vlen_dtype(d.dtype)
            if h5py.check_string_dtype(d.dtype) is not None:
                dtype = "str"
            elif base is not None:
                dtype = "vlen_i8" if np.dtype(base).kind in "iu" else "vlen_f8"
            else:
                dtype = d.dtype.name
            self.columns[name] = (dtype, d.shape[1:])
            if d.shape[0] < n:
                raise ValueError(f"table {group.name} of {group.file.filename} has {d.shape[0]} rows in column "
                                 f"{name!r}; the checkpoint expects {n}: the time series does not belong to it")
        for name in self.columns:
            group[name].resize(n, axis=0)
        self.n = int(n)
        return self

    def append(self, rows):
        missing = set(self.columns) - set(rows)  # extra keys (left-out empty columns) are ignored
        if missing:
            raise KeyError(f"missing columns {sorted(missing)} for table {self.group.name}")
        k = None
        for name, (dtype, trail) in self.columns.items():
            v = rows[name]
            if dtype not in ("vlen_i8", "vlen_f8", "str"):
                v = np.asarray(v, dtype=dtype).reshape((-1,) + trail)
            length = len(v)
            if k is None:
                k = length
            elif length != k:
                raise ValueError(f"column {name} of {self.group.name} has {length} rows, expected {k}")
        if not k:
            return
        # Strategy: write every column but `step` first; `step` last, so a reader of a
        # file killed mid-append sees the unfinished row as fill (-1) and drops it.
        order = [c for c in self.columns if c != "step"] + (["step"] if "step" in self.columns else [])
        for name in order:
            d = self.group[name]
            d.resize(self.n + k, axis=0)
            dtype = self.columns[name][0]
            if dtype in ("vlen_i8", "vlen_f8"):
                for i, item in enumerate(rows[name]):
                    d[self.n + i] = np.asarray(item, dtype=np.int64 if dtype == "vlen_i8" else np.float64)
            elif dtype == "str":
                for i, item in enumerate(rows[name]):
                    d[self.n + i] = str(item)
            else:
                d[self.n : self.n + k] = np.asarray(rows[name], dtype=dtype).reshape((k,) + self.columns[name][1])
        self.n += k


_GRAIN_COLUMNS = {
    "step": ("i8", ()), "id": ("i8", ()), "original_id": ("i8", ()), "parent_id": ("i8", ()),
    "generation": ("i8", ()), "mass": ("f8", ()), "mass_fraction": ("f8", ()), "pos": ("f8", (3,)),
    "quat": ("f8", (4,)),
    "vel": ("f8", (3,)), "angvel": ("f8", (3,)), "strength": ("f8", ()),
}
_CONTACT_COLUMNS = {
    "step": ("i8", ()), "pair": ("i8", (2,)), "wall": ("bool", ()), "force": ("f8", (3,)), "point": ("f8", (3,)),
}
_EVENT_COLUMNS = {
    "step": ("i8", ()), "time": ("f8", ()), "parent": ("i8", ()), "n_fragments": ("i8", ()),
    "fragments": ("vlen_i8", ()), "masses": ("vlen_f8", ()), "sigma_v": ("f8", ()), "sigma_T": ("f8", ()),
    "n_couples": ("i8", ()), "mechanism": ("str", ()), "fines_mass": ("f8", ()),
    "min_fragment_volume": ("f8", ()), "min_fragment_limit": ("str", ()),
}

#: Number of sieves of the ``grading_passing`` column (log-spaced, minimum fragment to
#: largest original grain).
N_SIEVES = 33
_SHAPE_COLUMNS = dict(
    {"id": ("i8", ()), "step": ("i8", ()), "original_id": ("i8", ()), "parent_id": ("i8", ()),
     "generation": ("i8", ()), "mass": ("f8", ())},
    **{k: ("f8", ()) for k in SHAPE_FIELDS},
    principal_axes=("f8", (3,)), box_sides=("f8", (3,)), equivalent_diameter=("f8", ()),
)


#: The ``units`` attribute of every dataset of ``timeseries.h5``, by table and column
#: (SI; "1" for a dimensionless number, "—" for an id, a count, a flag or text). A
#: column of ``energy_*`` is in J. A table that is not listed (an experiment's own, see
#: :meth:`Recorder.record_extra`) gives its units when it is made.
UNITS = {
    "series": {
        "step": "—", "time": "s", "top_displacement": "m", "top_force": "N", "bottom_force": "N",
        "top_force_vec": "N", "bottom_force_vec": "N", "wall_pos": "m", "wall_force": "N", "grain_count": "—", "fine_body_count": "—",
        "mass_total": "kg", "mass_fraction_min": "1", "mass_fraction_mean": "1", "mass_fraction_max": "1",
        "mass_share_min": "1", "mass_share_mean": "1", "mass_share_max": "1", "mean_displacement": "m",
        "original_displacement": "m", "kinetic_energy": "J", "kinetic_energy_translational": "J",
        "kinetic_energy_rotational": "J", "euler": "rad", "largest_id": "—", "largest_quat": "1",
        "largest_mass_fraction": "1", "mean_contact_force": "N", "max_contact_force": "N", "n_contacts": "—",
        "n_wall_contacts": "—", "grain_offset": "—", "contact_offset": "—", "contact_count": "—",
        "fines_mass": "kg", "fines_volume": "m³", "fines_momentum": "kg·m/s", "fines_mass_original": "kg",
        "mass_balance": "1", "grading_passing": "1", "relative_breakage": "1", "dt": "s", "dt_min": "s",
        "dt_max": "s", "energy_residual": "J",
        **{f"energy_{name}": "J" for name in _an.ENERGY_TERMS},
    },
    "grains": {
        "step": "—", "id": "—", "original_id": "—", "parent_id": "—", "generation": "—", "mass": "kg",
        "mass_fraction": "1", "pos": "m", "quat": "1", "vel": "m/s", "angvel": "rad/s", "strength": "Pa",
    },
    "contacts": {"step": "—", "pair": "—", "wall": "—", "force": "N", "point": "m"},
    "events": {
        "step": "—", "time": "s", "parent": "—", "n_fragments": "—", "fragments": "—", "masses": "kg",
        "sigma_v": "Pa", "sigma_T": "Pa", "n_couples": "—", "mechanism": "—", "fines_mass": "kg",
        "min_fragment_volume": "m³", "min_fragment_limit": "—",
    },
    "shapes": {
        "id": "—", "step": "—", "original_id": "—", "parent_id": "—", "generation": "—", "mass": "kg",
        "volume": "m³", "surface_area": "m²", "sphericity": "1", "elongation": "1", "roughness": "1/m",
        "aspect_ratio": "1", "elongation_li": "1", "flatness": "1", "convexity": "1", "hull_area_ratio": "1",
        "principal_axes": "m", "box_sides": "m", "equivalent_diameter": "m",
    },
}


def _series_columns(n_orig, n_wall):
    o, w = (n_orig,), (n_wall,)
    cols = {
        "step": ("i8", ()), "time": ("f8", ()), "top_displacement": ("f8", ()),
        "top_force": ("f8", ()), "bottom_force": ("f8", ()),
        "top_force_vec": ("f8", (3,)), "bottom_force_vec": ("f8", (3,)),
        "wall_pos": ("f8", w + (3,)), "wall_force": ("f8", w + (3,)),
        "grain_count": ("i8", ()), "fine_body_count": ("i8", ()), "mass_total": ("f8", ()),
        "mass_fraction_min": ("f8", ()), "mass_fraction_mean": ("f8", ()), "mass_fraction_max": ("f8", ()),
        "mass_share_min": ("f8", ()), "mass_share_mean": ("f8", ()), "mass_share_max": ("f8", ()),
        "mean_displacement": ("f8", ()), "original_displacement": ("f8", o + (3,)),
        "kinetic_energy": ("f8", ()), "kinetic_energy_translational": ("f8", ()),
        "kinetic_energy_rotational": ("f8", ()),
        "euler": ("f8", o + (3,)), "largest_id": ("i8", o), "largest_quat": ("f8", o + (4,)),
        "largest_mass_fraction": ("f8", o),
        "mean_contact_force": ("f8", ()), "max_contact_force": ("f8", ()),
        "n_contacts": ("i8", ()), "n_wall_contacts": ("i8", ()),
        "grain_offset": ("i8", ()), "contact_offset": ("i8", ()), "contact_count": ("i8", ()),
        "fines_mass": ("f8", ()), "fines_volume": ("f8", ()), "fines_momentum": ("f8", (3,)),
        "fines_mass_original": ("f8", o),
        "mass_balance": ("f8", ()), "grading_passing": ("f8", (N_SIEVES,)), "relative_breakage": ("f8", ()),
        "dt": ("f8", ()), "dt_min": ("f8", ()), "dt_max": ("f8", ()),
    }
    cols.update({f"energy_{name}": ("f8", ()) for name in _an.ENERGY_TERMS})
    cols["energy_residual"] = ("f8", ())
    return cols


def _json_default(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Path):
        return str(v)
    return repr(v)


# ---------------------------------------------------------------------------
