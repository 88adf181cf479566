"""Quantities of the paper's figures (Figs. 11, 15-19, 21): pure functions over numpy arrays, and readers of a run's outputs.

Contract: the functions in the first part take plain arrays in SI units (the fields
of an :class:`idem_yade.results.output.Snapshot`) and return numbers or arrays; they never
touch files. The readers (``load_*``) open ``<out>/timeseries.h5`` as written by
:class:`idem_yade.results.output.Recorder` and return plain dicts of numpy arrays, so a
plot or a notebook needs nothing of the engines.

Conventions:

- Quaternions are ``(w, x, y, z)``, body → world (YADE's ``state.ori``).
- Euler angles (Fig. 17) default to **extrinsic x-y-z**: α about world x, then β about
  world y, then γ about world z, ``R = Rz(γ) Ry(β) Rx(α)`` (scipy's
  ``Rotation.as_euler("xyz")``), radians. This convention is regular near the
  identity, where every grain starts. ``convention="zxz"`` gives the proper Euler
  angles ``R = Rz(φ) Rx(θ) Rz(ψ)`` (scipy's ``"ZXZ"``), singular at θ = 0.
- The paper's names of the three rotations (its discussion of Fig. 17: "around its Y
  axis (yaw)", "the pitch direction (Z axis)") are roll about x, **yaw about y** and
  **pitch about z**, z being the loading axis: :data:`PAPER_AXIS_NAMES`. They are not
  the aerospace names (pitch about y, yaw about z); the plots give both the axis and
  the paper's name.
- Mass fraction (Fig. 15) is the paper's, ``m_grain / m_(its original grain)``
  (:func:`grain_mass_fractions`); the share of the total initial mass,
  ``m_grain / sum(m_original)``, is a separate quantity (:func:`mass_shares`).
- Angular velocities are in the world frame; principal inertia in the body frame.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..particles import frames as _frames
from ..particles import shape as _shape

__all__ = [
    "quat_to_matrix",
    "quat_multiply",
    "quat_conjugate",
    "euler_angles",
    "KineticEnergy",
    "kinetic_energy",
    "MassFractions",
    "grain_mass_fractions",
    "mass_fractions",
    "mass_shares",
    "rotation_increments",
    "mean_rotation_increment",
    "PAPER_AXIS_NAMES",
    "original_displacements",
    "mean_displacement",
    "largest_descendants",
    "wall_axial_force",
    "mean_contact_force",
    "force_chains",
    "Run",
    "TIMESERIES_NAME",
    "load_run",
    "load_timeseries",
    "load_params",
    "load_events",
    "load_grains",
    "load_contacts",
    "load_shapes",
    "rows_at_step",
    "SHAPE_FIELDS",
    "EventForces",
    "BreakageSummary",
    "breakage_summary",
    "FRACTAL_DIMENSION",
    "sieve_sizes",
    "grading_curve",
    "fractal_grading",
    "grading_area",
    "relative_breakage",
    "ENERGY_TERMS",
    "EnergyAccount",
]

#: The paper's names of the rotations about the world x, y and z axes (Fig. 17; z is the
#: loading axis). Its text calls the rotation about Y yaw and the one about Z pitch.
PAPER_AXIS_NAMES = {"x": "roll", "y": "yaw", "z": "pitch"}

#: File name of the HDF5 time series inside an output directory.
TIMESERIES_NAME = "timeseries.h5"

#: Shape descriptors stored per grain, in the order of the ``/shapes`` table: the scalar
#: fields of :class:`idem_yade.particles.shape.ShapeDescriptors` (the paper's Eqs. 17-20 are
#: ``elongation``, ``roughness``, ``aspect_ratio`` and ``sphericity``).
SHAPE_FIELDS = _shape.SCALAR_FIELDS


# ---------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------

def _rows(name, value, width, dtype=np.float64):
    a = np.asarray(value, dtype=dtype)
    if width is None:
        if a.ndim != 1:
            raise ValueError(f"{name} must be a 1-D array, got shape {a.shape}")
    elif a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}), got {a.shape}")
    return a


def _same_length(**arrays):
    lengths = {k: v.shape[0] for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"arrays must have the same length, got {lengths}")
    return next(iter(lengths.values()))


# ---------------------------------------------------------------------------
# rotations
# ---------------------------------------------------------------------------

def quat_to_matrix(quat):
    """Rotation matrices of unit quaternions.

    Parameters
    ----------
    quat : (N, 4) or (4,) array
        ``(w, x, y, z)``; normalised here (a zero quaternion is an error).

    Returns
    -------
    (N, 3, 3) or (3, 3) float64
        ``R`` with ``world = R @ body``.
    """
    q = np.asarray(quat, dtype=np.float64)
    single = q.ndim == 1
    q = np.atleast_2d(q)
    if q.shape[-1] != 4 or q.ndim != 2:
        raise ValueError(f"quat must have shape (N, 4) or (4,), got {np.shape(quat)}")
    norm = np.linalg.norm(q, axis=1)
    if np.any(~np.isfinite(norm)) or np.any(norm == 0.0):
        bad = int(np.flatnonzero(~np.isfinite(norm) | (norm == 0.0))[0])
        raise ValueError(f"quat row {bad} = {q[bad].tolist()} is not a rotation (zero or non-finite)")
    r = _frames.quat_to_matrix(q / norm[:, None])
    return r[0] if single else r


# one implementation of quaternion algebra in the package: idem_yade.particles.frames
quat_multiply = _frames.quat_multiply
quat_conjugate = _frames.quat_conjugate


def euler_angles(quat, *, convention="xyz"):
    """Euler angles of rotations given as quaternions (Fig. 17), radians.

    Parameters
    ----------
    quat : (N, 4) or (4,) array
        ``(w, x, y, z)``, body → world.
    convention : {"xyz", "zxz"}
        ``"xyz"``: extrinsic roll-pitch-yaw ``(α, β, γ)`` with ``R = Rz(γ) Ry(β) Rx(α)``,
        α, γ in (-π, π], β in [-π/2, π/2]. ``"zxz"``: proper Euler ``(φ, θ, ψ)`` with
        ``R = Rz(φ) Rx(θ) Rz(ψ)``, θ in [0, π]. At a gimbal lock (β = ±π/2, or θ = 0
        or π) the first angle is set to 0 and the third carries the rotation.

    Returns
    -------
    (N, 3) or (3,) float64
    """
    if convention not in ("xyz", "zxz"):
        raise ValueError(f"convention must be 'xyz' or 'zxz', got {convention!r}")
    single = np.asarray(quat).ndim == 1
    out = _euler_of_matrices(quat_to_matrix(np.atleast_2d(quat)), convention)
    return out[0] if single else out


def _euler_of_matrices(r, convention):
    """(N, 3) Euler angles of (N, 3, 3) rotation matrices (see :func:`euler_angles`)."""
    eps = 1e-9
    out = np.empty((r.shape[0], 3))
    if convention == "xyz":
        s = np.clip(-r[:, 2, 0], -1.0, 1.0)
        beta = np.arcsin(s)
        lock = np.abs(s) > 1.0 - eps
        alpha = np.where(lock, 0.0, np.arctan2(r[:, 2, 1], r[:, 2, 2]))
        gamma = np.where(lock, np.arctan2(-r[:, 0, 1], r[:, 1, 1]), np.arctan2(r[:, 1, 0], r[:, 0, 0]))
        out[:, 0], out[:, 1], out[:, 2] = alpha, beta, gamma
    else:
        c = np.clip(r[:, 2, 2], -1.0, 1.0)
        theta = np.arccos(c)
        lock = np.abs(c) > 1.0 - eps
        phi = np.where(lock, 0.0, np.arctan2(r[:, 0, 2], -r[:, 1, 2]))
        # with φ = 0: at θ = 0, R = Rz(ψ); at θ = π, R = diag(1, -1, -1) Rz(ψ)
        psi_lock = np.where(c > 0.0, np.arctan2(r[:, 1, 0], r[:, 0, 0]), np.arctan2(-r[:, 1, 0], r[:, 0, 0]))
        psi = np.where(lock, psi_lock, np.arctan2(r[:, 2, 0], r[:, 2, 1]))
        out[:, 0], out[:, 1], out[:, 2] = phi, theta, psi
    return out


def rotation_increments(euler):
    """Rotation of each grain between consecutive output rows (Fig. 17 a-c), as Euler angles.

    Parameters
    ----------
    euler : (T, O, 3) or (T, 3) array
        Cumulative rotations since the start in the extrinsic x-y-z convention of
        :func:`euler_angles` (the ``euler`` column of the time series), rad; NaN rows
        (no grain) are allowed.

    Returns
    -------
    (T, O, 3) or (T, 3) float64
        Row k holds the x-y-z angles (α, β, γ) of the world-frame increment
        ``R_k R_(k-1)^T``; row 0, and rows next to a NaN row, are NaN. For the small
        rotations of one output interval these are the rotation vector's components.
    """
    e = np.asarray(euler, dtype=np.float64)
    if e.ndim not in (2, 3) or e.shape[-1] != 3:
        raise ValueError(f"euler must have shape (T, O, 3) or (T, 3), got {e.shape}")
    single = e.ndim == 2
    e = e[:, None, :] if single else e
    t, o, _ = e.shape
    out = np.full(e.shape, np.nan)
    if t >= 2:
        ok = np.all(np.isfinite(e[1:]), axis=-1) & np.all(np.isfinite(e[:-1]), axis=-1)
        if ok.any():
            a, b = e[1:][ok], e[:-1][ok]
            r1, r0 = _rot_xyz(a), _rot_xyz(b)
            inc = np.einsum("nij,nkj->nik", r1, r0)  # R_k R_(k-1)^T
            out[1:][ok] = _euler_of_matrices(inc, "xyz")
    return out[:, 0, :] if single else out


def _rot_xyz(angles):
    """(N, 3, 3) ``Rz(γ) Ry(β) Rx(α)`` of (N, 3) extrinsic x-y-z angles."""
    a, b, g = angles[:, 0], angles[:, 1], angles[:, 2]
    ca, sa, cb, sb, cg, sg = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    r = np.empty((angles.shape[0], 3, 3))
    r[:, 0, 0] = cg * cb
    r[:, 0, 1] = cg * sb * sa - sg * ca
    r[:, 0, 2] = cg * sb * ca + sg * sa
    r[:, 1, 0] = sg * cb
    r[:, 1, 1] = sg * sb * sa + cg * ca
    r[:, 1, 2] = sg * sb * ca - cg * sa
    r[:, 2, 0] = -sb
    r[:, 2, 1] = cb * sa
    r[:, 2, 2] = cb * ca
    return r


def mean_rotation_increment(euler):
    """The paper's "average rotation in each time step" (Fig. 17 a-c), rad: ``mean(|Δα|, |Δβ|, |Δγ|)``.

    ``euler`` as in :func:`rotation_increments`; returns (T, O) or (T,), NaN in row 0.
    """
    return np.mean(np.abs(rotation_increments(euler)), axis=-1)


# ---------------------------------------------------------------------------
# energy, mass, displacement
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class KineticEnergy:
    """Kinetic energy of a set of rigid grains (Fig. 16), J."""

    translational: float
    rotational: float

    @property
    def total(self):
        return self.translational + self.rotational


def kinetic_energy(mass, inertia, quat, vel, angvel):
    """Translational ½ m v² plus rotational ½ ωᵦᵀ I ωᵦ, summed over grains.

    Parameters
    ----------
    mass : (G,) kg
    inertia : (G, 3) principal moments, body frame, kg·m²
    quat : (G, 4) ``(w, x, y, z)`` body → world
    vel : (G, 3) m/s
    angvel : (G, 3) rad/s, world frame (rotated here into the body frame, ωᵦ = Rᵀ ω)

    Returns
    -------
    KineticEnergy
    """
    m = _rows("mass", mass, None)
    inertia = _rows("inertia", inertia, 3)
    q = _rows("quat", quat, 4)
    v = _rows("vel", vel, 3)
    w = _rows("angvel", angvel, 3)
    if _same_length(mass=m, inertia=inertia, quat=q, vel=v, angvel=w) == 0:
        return KineticEnergy(0.0, 0.0)
    wb = np.einsum("gji,gj->gi", quat_to_matrix(q), w)
    return KineticEnergy(
        translational=float(0.5 * np.sum(m * np.sum(v * v, axis=1))),
        rotational=float(0.5 * np.sum(inertia * wb * wb)),
    )


@dataclass(frozen=True)
class MassFractions:
    """Min, mean and max over the grains of a mass ratio (Fig. 15); NaN without grains."""

    min: float
    mean: float
    max: float

    @classmethod
    def of(cls, values):
        """The min, mean and max of an array of ratios (NaNs if it is empty)."""
        v = np.asarray(values, dtype=np.float64)
        if v.size == 0:
            return cls(math.nan, math.nan, math.nan)
        return cls(float(v.min()), float(v.mean()), float(v.max()))


def grain_mass_fractions(mass, original_ids, initial_ids, initial_mass):
    """The paper's mass fraction of every grain (Fig. 15): ``m_grain / m_(its original grain)``.

    Parameters
    ----------
    mass : (G,) kg
    original_ids : (G,) int
        Root ancestor of each grain (an original grain's own id).
    initial_ids : (O,) int
        The original grains.
    initial_mass : (O,) kg
        Their masses at the start (> 0).

    Returns
    -------
    (G,) float64
        1 for an unbroken original; the fractions of one original's fragments add up to
        1 as long as no mass leaves the grains.
    """
    m = _rows("mass", mass, None)
    orig = _rows("original_ids", original_ids, None, np.int64)
    ids0 = _rows("initial_ids", initial_ids, None, np.int64)
    m0 = _rows("initial_mass", initial_mass, None)
    _same_length(mass=m, original_ids=orig)
    _same_length(initial_ids=ids0, initial_mass=m0)
    if np.any(~np.isfinite(m0)) or np.any(m0 <= 0.0):
        bad = int(np.flatnonzero(~np.isfinite(m0) | (m0 <= 0.0))[0])
        raise ValueError(f"initial_mass of original {int(ids0[bad])} must be finite and > 0 kg, got {m0[bad]!r}")
    if m.size == 0:
        return np.zeros(0)
    order = np.argsort(ids0, kind="stable")
    k = np.clip(np.searchsorted(ids0[order], orig), 0, max(ids0.size - 1, 0))
    if ids0.size == 0 or np.any(ids0[order][k] != orig):
        unknown = sorted(set(orig.tolist()) - set(ids0.tolist()))
        raise ValueError(f"original ids {unknown[:5]} of some grains are not among the initial ids")
    return m / m0[order][k]


def mass_fractions(mass, original_ids, initial_ids, initial_mass):
    """Min, mean and max of the paper's mass fraction over the grains (Fig. 15).

    See :func:`grain_mass_fractions`. With three unbroken originals all three are 1; the
    mean falls as grains break (the paper: by more than 70 % at the end of its run).
    """
    return MassFractions.of(grain_mass_fractions(mass, original_ids, initial_ids, initial_mass))


def mass_shares(mass, initial_total_mass):
    """Min, mean and max of ``mass / initial_total_mass`` over the grains: the share of the total.

    Not the paper's mass fraction (:func:`mass_fractions`): with three equal originals the
    mean share starts at 1/3 and is always 1 / grain count while no mass is lost.
    """
    m = _rows("mass", mass, None)
    total = float(initial_total_mass)
    if not math.isfinite(total) or total <= 0.0:
        raise ValueError(f"initial_total_mass must be finite and > 0 kg, got {initial_total_mass!r}")
    return MassFractions.of(m / total)


def original_displacements(mass, pos, original_ids, initial_ids, initial_pos):
    """Displacement of the material of each original grain, (O, 3) m.

    The material of original grain o is all grains whose root ancestor is o; its
    position is their mass-weighted centroid, which breakage leaves unchanged (mass and
    momentum are conserved), so the curve is continuous through breakage events.
    Rows of originals with no grain left are NaN.
    """
    m = _rows("mass", mass, None)
    p = _rows("pos", pos, 3)
    orig = _rows("original_ids", original_ids, None, np.int64)
    ids0 = _rows("initial_ids", initial_ids, None, np.int64)
    p0 = _rows("initial_pos", initial_pos, 3)
    _same_length(mass=m, pos=p, original_ids=orig)
    _same_length(initial_ids=ids0, initial_pos=p0)
    order = np.argsort(ids0, kind="stable")
    k = np.searchsorted(ids0[order], orig)
    k = np.clip(k, 0, max(ids0.size - 1, 0))
    if ids0.size == 0 or np.any(ids0[order][k] != orig):
        unknown = sorted(set(orig.tolist()) - set(ids0.tolist()))
        raise ValueError(f"original ids {unknown[:5]} of some grains are not among the initial ids")
    slot = order[k]
    msum = np.bincount(slot, weights=m, minlength=ids0.size)
    com = np.stack([np.bincount(slot, weights=m * p[:, a], minlength=ids0.size) for a in range(3)], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        com = com / msum[:, None]
    com[msum == 0.0] = np.nan
    return com - p0


def mean_displacement(mass, pos, original_ids, initial_ids, initial_pos):
    """Mean over original grains of ``|displacement|`` (Fig. 16), m; see :func:`original_displacements`."""
    d = original_displacements(mass, pos, original_ids, initial_ids, initial_pos)
    n = np.linalg.norm(d, axis=1)
    n = n[np.isfinite(n)]
    return float(n.mean()) if n.size else math.nan


def largest_descendants(original_ids, mass, originals):
    """Index of the heaviest grain descended from each original (Fig. 17), (O,) int, -1 if none.

    Ties go to the first grain in the given order.
    """
    orig = _rows("original_ids", original_ids, None, np.int64)
    m = _rows("mass", mass, None)
    _same_length(original_ids=orig, mass=m)
    originals = _rows("originals", originals, None, np.int64)
    out = np.full(originals.size, -1, dtype=np.int64)
    for k, o in enumerate(originals):
        idx = np.flatnonzero(orig == o)
        if idx.size:
            out[k] = idx[np.argmax(m[idx])]
    return out


def wall_axial_force(force, normal):
    """Compressive force on a wall along its normal, N: ``-F · n``.

    ``force`` (…, 3) is the force the wall receives from the grains, ``normal`` (…, 3)
    its unit normal pointing into the domain; grains pressing on the wall give a
    positive value.
    """
    f = np.asarray(force, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    return -np.sum(f * n, axis=-1)


# ---------------------------------------------------------------------------
# contacts
# ---------------------------------------------------------------------------

def mean_contact_force(force, is_wall):
    """Mean magnitude of the grain-grain contact forces (Fig. 18), N; 0 without any.

    Parameters
    ----------
    force : (C, 3) N
    is_wall : (C,) bool, True for grain-wall contacts (left out)
    """
    f = _rows("force", force, 3)
    w = _rows("is_wall", is_wall, None, bool)
    _same_length(force=f, is_wall=w)
    mag = np.linalg.norm(f[~w], axis=1)
    return float(mag.mean()) if mag.size else 0.0


def force_chains(force, is_wall, *, include_walls=False, threshold=None):
    """Contacts that carry the strong force network (Fig. 19): ``|F| >= threshold`` and ``|F| > 0``.

    "At least the mean" rather than "above the mean", so that a single contact, or
    contacts all carrying the same force, form a chain.

    Parameters
    ----------
    force : (C, 3) N
    is_wall : (C,) bool
    include_walls : bool
        Whether grain-wall contacts may belong to a chain (they are then compared with
        the same threshold).
    threshold : float or None
        N; None → the mean grain-grain contact force (:func:`mean_contact_force`).

    Returns
    -------
    (C,) bool
    """
    f = _rows("force", force, 3)
    w = _rows("is_wall", is_wall, None, bool)
    _same_length(force=f, is_wall=w)
    t = mean_contact_force(f, w) if threshold is None else float(threshold)
    mag = np.linalg.norm(f, axis=1)
    sel = (mag >= t) & (mag > 0.0)
    if not include_walls:
        sel &= ~w
    return sel


# ---------------------------------------------------------------------------
# readers
# ---------------------------------------------------------------------------

def _h5_path(out_dir):
    out = Path(out_dir)
    path = out / TIMESERIES_NAME if out.is_dir() or out.suffix != ".h5" else out
    if not path.is_file():
        raise FileNotFoundError(f"no {TIMESERIES_NAME} in {out} (is it the output directory of a run?)")
    return path


def _open(out_dir):
    import h5py

    # locking=False: a run still writing the file must not stop a reader
    path = _h5_path(out_dir)
    try:
        f = h5py.File(path, "r", locking=False)
    except OSError as exc:
        raise ValueError(f"{path} cannot be read as HDF5 ({exc}): it is damaged or not a time series") from None
    fmt = f.attrs.get("format")
    if fmt is not None and fmt != "idem_yade.timeseries":
        f.close()
        raise ValueError(f"{path} is not an idem_yade time series (format {fmt!r})")
    return f


def _read_table(group):
    """All columns of a table group, cut to the rows every column holds.

    A run killed while appending leaves at most one partial row: columns are cut to
    their common length and a trailing row whose ``step`` is still the fill value (-1)
    is dropped.
    """
    import h5py

    cols = {k: v for k, v in group.items() if isinstance(v, h5py.Dataset)}
    if not cols:
        return {}
    n = min(d.shape[0] for d in cols.values())
    if "step" in cols and n:
        step = cols["step"][:n]
        valid = np.flatnonzero(step >= 0)
        n = int(valid[-1]) + 1 if valid.size else 0
    out = {}
    for k, d in cols.items():
        a = d[:n]
        if h5py.check_string_dtype(d.dtype) is not None:
            a = np.array([s.decode("utf-8") if isinstance(s, bytes) else str(s) for s in a], dtype=object)
        out[k] = a
    return out


def load_params(out_dir):
    """The run parameters stored in the time series (a dict, as given to the Recorder)."""
    with _open(out_dir) as f:
        return json.loads(f.attrs.get("params", "{}"))


def load_timeseries(out_dir):
    """One row per output step: a dict of arrays (``step``, ``time``, ``top_force``, ...).

    See :class:`idem_yade.results.output.Recorder` for the columns and their units.
    """
    with _open(out_dir) as f:
        return _read_table(f["series"]) if "series" in f else {}


def load_events(out_dir):
    """Breakage events: dict of arrays, one entry per event (``fragments`` and ``masses`` are object arrays of arrays)."""
    with _open(out_dir) as f:
        return _read_table(f["events"]) if "events" in f else {}


def load_grains(out_dir):
    """Per-grain state, a long table with a ``step`` column: dict of arrays."""
    with _open(out_dir) as f:
        return _read_table(f["grains"]) if "grains" in f else {}


def load_contacts(out_dir):
    """Contact network, a long table with a ``step`` column: dict of arrays."""
    with _open(out_dir) as f:
        return _read_table(f["contacts"]) if "contacts" in f else {}


def load_shapes(out_dir):
    """Shape descriptors, one row per grain id (computed when the grain first appeared)."""
    with _open(out_dir) as f:
        return _read_table(f["shapes"]) if "shapes" in f else {}


@dataclass(frozen=True)
class Run:
    """Everything a run wrote to its time series; each table is a dict of arrays."""

    path: Path
    params: dict
    attrs: dict
    series: dict
    grains: dict
    contacts: dict
    events: dict
    shapes: dict

    @property
    def n_rows(self):
        return int(self.series["step"].size) if "step" in self.series else 0


def load_run(out_dir):
    """Read all tables of ``<out_dir>/timeseries.h5`` at once (one file open)."""
    with _open(out_dir) as f:
        attrs = {}
        for k, v in f.attrs.items():
            attrs[k] = v.tolist() if isinstance(v, np.ndarray) else v
        tables = {name: (_read_table(f[name]) if name in f else {})
                  for name in ("series", "grains", "contacts", "events", "shapes")}
        path = Path(f.filename)
    params = json.loads(attrs.pop("params", "{}"))
    return Run(path=path.parent, params=params, attrs=attrs, **tables)


def rows_at_step(table, step):
    """Rows of a long table (grains or contacts) at one output step: dict of arrays."""
    if not table:
        return {}
    sel = table["step"] == int(step)
    return {k: v[sel] for k, v in table.items()}


@dataclass(frozen=True)
class EventForces:
    """Top-wall force around one breakage event (N): the largest of the rows just before, the smallest just after."""

    step: int
    parent: int
    mechanism: str
    force_before: float
    force_after: float


@dataclass(frozen=True)
class BreakageSummary:
    """What a run's breakages amount to (the checks of the paper's Figs. 11 and 15).

    Attributes
    ----------
    originals : tuple of int
        Ids of the grains at the first recorded step.
    originals_broken : tuple of int
        Those that broke during the run.
    grain_count : (int, int)
        Number of grains at the first and the last recorded step.
    first_peak : float
        Largest top-wall force before the first breakage, N (NaN without breakage).
    events : tuple of EventForces
    """

    originals: tuple
    originals_broken: tuple
    grain_count: tuple
    first_peak: float
    events: tuple

    @property
    def force_drops_after_each_breakage(self):
        """True when the top-wall force right after every event is below the force right before it."""
        return all(e.force_after < e.force_before for e in self.events)


def breakage_summary(out_dir, *, window=3):
    """Summarise a run's breakages from its time series (see :class:`BreakageSummary`).

    ``window`` is the number of time-series rows looked at on each side of an event.
    """
    ts = load_timeseries(out_dir)
    ev = load_events(out_dir)
    grains = load_grains(out_dir)
    steps = ts["step"]
    force = ts["top_force"]
    first_step = steps[0]
    originals = tuple(int(i) for i in np.unique(grains["id"][grains["step"] == first_step])) if grains else ()
    parents = [int(p) for p in ev.get("parent", [])]
    events = []
    for s, p, m in zip(ev.get("step", []), parents, ev.get("mechanism", [])):
        i = int(np.searchsorted(steps, s, side="right"))
        before = force[max(0, i - window):i]
        after = force[i:i + window]
        events.append(EventForces(int(s), p, str(m), float(before.max()) if before.size else math.nan,
                                  float(after.min()) if after.size else math.nan))
    first_peak = float(force[steps <= events[0].step].max()) if events else math.nan
    return BreakageSummary(
        originals=originals,
        originals_broken=tuple(sorted(set(parents) & set(originals))),
        grain_count=(int(ts["grain_count"][0]), int(ts["grain_count"][-1])),
        first_peak=first_peak,
        events=tuple(events),
    )


# ---------------------------------------------------------------------------
# grading, relative breakage, energy account
# ---------------------------------------------------------------------------

#: Fractal dimension of the ultimate grading of relative breakage (Einav 2007).
FRACTAL_DIMENSION = 2.5


def _size_range(d_min, d_max):
    lo, hi = float(d_min), float(d_max)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi):
        raise ValueError(f"sizes must satisfy 0 < d_min < d_max (m), got d_min={d_min!r}, d_max={d_max!r}")
    return lo, hi


def sieve_sizes(d_min, d_max, n=17):
    """``n`` sieve openings spaced evenly in log size from ``d_min`` to ``d_max`` (m), (n,)."""
    lo, hi = _size_range(d_min, d_max)
    if int(n) < 2:
        raise ValueError(f"n must be >= 2 sieves, got {n!r}")
    return np.geomspace(lo, hi, int(n))


def _grading_input(sizes, masses, fines_mass):
    d = _rows("sizes", sizes, None)
    m = _rows("masses", masses, None)
    _same_length(sizes=d, masses=m)
    fines = float(fines_mass)
    if not (math.isfinite(fines) and fines >= 0.0):
        raise ValueError(f"fines_mass must be finite and >= 0 kg, got {fines_mass!r}")
    if np.any(~np.isfinite(d)) or np.any(d <= 0.0) or np.any(~np.isfinite(m)) or np.any(m < 0.0):
        raise ValueError("sizes must be finite and > 0 (m), masses finite and >= 0 (kg)")
    total = float(m.sum()) + fines
    if total <= 0.0:
        raise ValueError("no mass: the grains' and the fines' masses add up to 0")
    return d, m, fines, total


def grading_curve(sizes, masses, sieves, *, fines_mass=0.0):
    """Mass fraction passing each sieve (the grading curve), with the fines as the smallest class.

    A grain passes a sieve of opening ``s`` when its size is at most ``s``; the fines
    (material below the minimum fragment, which left the simulation) pass every sieve.

    Parameters
    ----------
    sizes : (G,) float
        Grain sizes, m (the volume-equivalent diameters).
    masses : (G,) float
        Grain masses, kg.
    sieves : (K,) float
        Sieve openings, m, increasing.
    fines_mass : float
        Mass of the fines, kg.

    Returns
    -------
    (K,) float64
        Fraction of the total mass (grains + fines) passing, in [0, 1].
    """
    d, m, fines, total = _grading_input(sizes, masses, fines_mass)
    s = _rows("sieves", sieves, None)
    if s.size and (np.any(np.diff(s) <= 0.0) or s[0] <= 0.0):
        raise ValueError("sieves must be positive and increasing")
    order = np.argsort(d)
    cum = np.concatenate([[0.0], np.cumsum(m[order])])
    k = np.searchsorted(d[order], s, side="right")
    return (fines + cum[k]) / total


def fractal_grading(sieves, d_min, d_max, *, dimension=FRACTAL_DIMENSION):
    """The ultimate fractal grading ``F_u(d) = (d / d_max)^(3 − D)`` on ``[d_min, d_max]`` (Einav 2007).

    Below ``d_min`` (the minimum fragment) the material is fines: ``F_u(d_min)`` is the
    fines fraction of the ultimate grading. Values clipped to [0, 1] outside the range
    (constant below ``d_min``).
    """
    lo, hi = _size_range(d_min, d_max)
    a = 3.0 - float(dimension)
    if not (math.isfinite(a) and a > 0.0):
        raise ValueError(f"dimension must be < 3, got {dimension!r}")
    s = np.clip(_rows("sieves", sieves, None), lo, hi)
    return (s / hi) ** a


def grading_area(sizes, masses, d_min, d_max, *, fines_mass=0.0):
    """``∫ F(d) d(ln d)`` over ``[d_min, d_max]`` of the grading curve :func:`grading_curve`, exactly.

    The area under the grading curve drawn against log size, as Einav's relative
    breakage measures it. A grain of size ``d_g`` adds its mass fraction times
    ``ln(d_max / max(d_g, d_min))`` (nothing if it is larger than ``d_max``); the fines
    add theirs times ``ln(d_max / d_min)``.
    """
    lo, hi = _size_range(d_min, d_max)
    d, m, fines, total = _grading_input(sizes, masses, fines_mass)
    span = np.log(hi / np.clip(d, lo, hi))
    return float((fines * math.log(hi / lo) + np.sum(m * span)) / total)


def relative_breakage(sizes, masses, initial_sizes, initial_masses, d_min, d_max, *, fines_mass=0.0,
                      dimension=FRACTAL_DIMENSION):
    """Relative breakage ``B_r`` (Einav 2007) of a grading against the initial and the ultimate ones.

    ``B_r = B_t / B_p``: the area between the current and the initial grading curves
    over the area between the ultimate fractal grading (:func:`fractal_grading`, D = 2.5
    from ``d_max``, the largest original grain, down to ``d_min``, the minimum fragment)
    and the initial one; areas against log size over ``[d_min, d_max]``
    (:func:`grading_area`). 0 for the initial grading, 1 for the ultimate one.

    Parameters
    ----------
    sizes, masses : (G,) float
        The grains now, m and kg.
    initial_sizes, initial_masses : (G0,) float
        The original grains.
    d_min, d_max : float
        m.
    fines_mass : float
        kg, now (the initial grading has none).
    dimension : float
        Fractal dimension D of the ultimate grading.

    Returns
    -------
    float
    """
    lo, hi = _size_range(d_min, d_max)
    a = 3.0 - float(dimension)
    if not (math.isfinite(a) and a > 0.0):
        raise ValueError(f"dimension must be < 3, got {dimension!r}")
    area0 = grading_area(initial_sizes, initial_masses, lo, hi)
    area_u = (1.0 - (lo / hi) ** a) / a  # ∫ (d/d_max)^a d(ln d), fines included in F_u
    area = grading_area(sizes, masses, lo, hi, fines_mass=fines_mass)
    if area_u <= area0:
        raise ValueError("the initial grading is already as fine as the ultimate one: B_r is undefined")
    return (area - area0) / (area_u - area0)


#: Terms of the energy account, J, in the order of the ``energy_*`` columns of the time
#: series: what went in (the work of the walls and of gravity) and where it is (elastic
#: energy in the contacts, kinetic energy) or went (dissipated by local damping and by
#: friction, carried away with the fines, released when grains were replaced by
#: fragments).
ENERGY_TERMS = ("wall_work", "gravity_work", "elastic", "kinetic", "damping", "friction", "fines", "breakage")


@dataclass(frozen=True)
class EnergyAccount:
    """The energy account of a run at one step (docs/design.md §7), J.

    ``wall_work + gravity_work = elastic + kinetic + damping + friction + fines +
    breakage + residual``: the residual is what the other terms miss.

    Attributes
    ----------
    wall_work : float
        Work of the walls on the grains since the start.
    gravity_work : float
        Work of gravity on the grains.
    elastic : float
        Elastic energy in the contact springs now (normal ``½ K δ²`` and tangential
        ``½ |F_t|² / K_t`` per node).
    kinetic : float
        Kinetic energy of the grains now (translation and rotation).
    damping : float
        Dissipated by the local damping.
    friction : float
        Dissipated by Coulomb sliding (NaN when the contact model does not sum it).
    fines : float
        Carried away with the fines: their kinetic energy and the elastic energy of
        their springs when they left.
    breakage : float
        Elastic energy released when grains were replaced by fragments (springs whose
        history was lost; negative when new contacts between fragments store energy).
    """

    wall_work: float
    gravity_work: float
    elastic: float
    kinetic: float
    damping: float
    friction: float
    fines: float
    breakage: float

    @property
    def work(self):
        """Energy put in: the walls' and gravity's work, J."""
        return self.wall_work + self.gravity_work

    @property
    def accounted(self):
        """Sum of where the energy is and went (NaN friction counted as 0), J."""
        f = 0.0 if math.isnan(self.friction) else self.friction
        return self.elastic + self.kinetic + self.damping + f + self.fines + self.breakage

    @property
    def residual(self):
        """``work − accounted``, J."""
        return self.work - self.accounted

    def as_dict(self):
        return {name: float(getattr(self, name)) for name in ENERGY_TERMS}
