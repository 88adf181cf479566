"""The breakage entry point the engines call: stress criterion, then fracture surfaces and fragments (paper §2.2, Algorithm 1).

Contract: :func:`break_particle` takes one :class:`~idem_yade.particles.particle.ImageParticle`
with its world pose and velocities and the forces on it (plain arrays, world frame, SI)
and returns a frozen :class:`BreakResult`: either ``broken=False`` with the reason, or
the fragments (new particles placed in the world), the sheets and paths, the stresses
and the mechanism. It never changes its inputs. :func:`check_criterion` is the cheap
part alone (stress and criterion), for the engines to call on every check interval.

The stages and how each is read are in docs/design.md §5; the algorithms live in
:mod:`idem_yade.breakage.stress`, :mod:`idem_yade.breakage.fracture` and :mod:`idem_yade.breakage.fragment`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import fines as _fn
from . import fracture as _fr
from . import fragment as _fg
from . import stress as _st

__all__ = [
    "LOAD_TOLERANCE",
    "CASCADE_DEPTH",
    "PATCH_SAMPLES",
    "STAGES",
    "COSTS",
    "FIELD_LOADS",
    "BreakageConfig",
    "CriterionCheck",
    "BreakResult",
    "check_criterion",
    "break_particle",
]

log = logging.getLogger(__name__)

#: How far outside a grain's surface a load point may lie, as a fraction of the grain's
#: volume-equivalent diameter (at least two voxels): contact points are at most a node
#: overlap outside it, patch points (force-weighted means of nodes) inside it.
LOAD_TOLERANCE = 0.05

#: Most generations of fragments that break again at once in one event (``BreakageConfig.cascade``).
CASCADE_DEPTH = 6

#: Stage names of :attr:`BreakResult.timings`, in pipeline order.
STAGES = ("stress", "field", "dijkstra", "sheet", "split", "particles")
#: Values of :attr:`BreakageConfig.cost`.
COSTS = ("stress", "uniform")
#: Values of :attr:`BreakageConfig.field_loads`.
FIELD_LOADS = ("couple", "all")


@dataclass(frozen=True)
class BreakageConfig:
    """Material and method parameters of breakage (SI units).

    Attributes
    ----------
    criterion : {"both", "tresca", "von_mises", "either"}
        Breakage rule (:func:`idem_yade.breakage.stress.criterion_met`); "both" is the paper's.
    strength : float
        σ_B, Pa (Table 1: 100 MPa; 45 MPa in the validation).
    weibull_m : float
        Weibull modulus m of the size effect (Eq. 16) and of random strengths.
    coupling_fraction : float
        In [0, 1]: a contact is coupled with the strongest when its force is at least
        this fraction of the strongest's.
    min_fragment_fraction : float
        The minimum fragment as a fraction of the volume of the original grain a grain
        descends from, in (0, 0.5) (:func:`idem_yade.breakage.fragment.minimum_fragment`).
        Pieces below the minimum join a neighbour (Eq. 15); a failing grain that cannot
        be cut into two pieces above it is comminuted: all of it is fines.
    min_fragment_size : float or None
        The minimum fragment as a volume-equivalent diameter, m; when given it is used
        instead of ``min_fragment_fraction``.
    min_fragment_voxels : int
        The voxel floor: a piece of fewer voxels cannot be resolved, whatever the
        physical minimum. When it is the larger of the two it binds, and the results
        say so (``MinimumFragment.limit == "voxels"``).
    n_angles : int
        Orientations of the sheet's plane tried about the contact axis (in [0, π)).
    sheet_smoothing : float
        Gaussian sigma of the sheet's height field as a fraction of the grain's
        volume-equivalent diameter, in [0, 0.25] (0.02: one voxel at 48 voxels across).
    flatness_penalty : float
        Cost per voxel of change of the sheet's height (cost scale 1: a slope of 1
        costs this fraction of a unit cost per length), so that equal costs resolve to
        the flattest sheet; the same at any resolution.
    epsilon : float
        Least cost of a voxel (the most stressed), > 0.
    cost : {"stress", "uniform"}
        "stress": the inverted Boussinesq stress on a log scale
        (:func:`~idem_yade.breakage.fracture.stress_cost`); "uniform": the same cost
        everywhere, so the path is the shortest one and the sheet the flattest — the
        geodesic reference, to see what the stress adds.
    field_loads : {"couple", "all"}
        The loads whose Boussinesq fields add up in a couple's field: "couple" — the
        couple's two and every load that is in no couple (they stress the grain and
        bend its fractures, but start none); "all" — every load.
    cost_percentiles : (float, float)
        Percentiles of S over the grain (0–100) that map to C = 1 + ε and C = ε.
    cascade : bool
        If True, the fragments of a failure are checked at once under their share of
        the loads that broke it, at the instant it failed (each patch's disc of
        contact shared by its area on each fragment; the loads scaled to where the
        parent just met its criterion):
        one that meets the criterion with its own strength (Eq. 16) and can be cut
        (at least twice the minimum fragment) breaks in the same event, and so on, up
        to :data:`CASCADE_DEPTH` generations — a crack that branches, so that one
        failure can give three pieces or more. False: one generation per call (the
        pieces wait for the next check). The engines turn it on
        (:func:`idem_yade.runner.loop.breakage_config`).
    resample_voxels : float or None
        Fragments fewer voxels across (volume-equivalent) than this are re-sampled on a
        finer grid from the parent's smooth field, so every body keeps about this many
        voxels across (:mod:`idem_yade.breakage.resample`; 10 is
        :data:`~idem_yade.breakage.resample.RESAMPLE_VOXELS`), with the mass of their
        voxels; then the minimum fragment is the physical one alone (no voxel floor:
        ``min_fragment_voxels`` is not used). None (the default): every fragment at its
        parent's voxel size, and the voxel floor applies.
    fines : {"bodies", "vanish"}
        What the fines (chips below the minimum fragment, comminuted grains) become in
        the engines: "bodies" — one unbreakable sphere body per 26-connected
        chip, of its exact mass, inside its voxels, carrying load
        (:mod:`idem_yade.breakage.fines`); "vanish" (default, until fine bodies are
        cheap: see docs/performance.md) — they leave the mechanics and are booked in the
        run's fines record only.
        :func:`break_particle` returns the chips either way.
    random_strength : bool
        If True, :meth:`initial_strengths` draws σ_B per grain from a Weibull
        distribution of scale ``strength`` and modulus ``weibull_m``; off by default.
    seed : int or None
        Seed of those draws.
    """

    criterion: str = "both"
    strength: float = 100e6
    weibull_m: float = 3.0
    coupling_fraction: float = 0.5
    min_fragment_fraction: float = 0.005
    min_fragment_size: float | None = None
    min_fragment_voxels: int = 64
    n_angles: int = 24
    sheet_smoothing: float = 0.02
    flatness_penalty: float = 2e-3
    epsilon: float = 1e-3
    cost: str = "stress"
    field_loads: str = "couple"
    cost_percentiles: tuple = (1.0, 99.0)
    cascade: bool = False
    resample_voxels: float | None = None
    fines: str = "vanish"
    random_strength: bool = False
    seed: int | None = None

    def __post_init__(self):
        if self.criterion not in _st.CRITERIA:
            raise ValueError(f"criterion must be one of {_st.CRITERIA}, got {self.criterion!r}")
        for name in ("strength", "weibull_m", "epsilon"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite positive number, got {v!r}")
        for name in ("sheet_smoothing", "flatness_penalty"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not isinstance(self.cascade, bool):
            raise ValueError(f"cascade must be True or False, got {self.cascade!r}")
        if not (0.0 <= self.coupling_fraction <= 1.0):
            raise ValueError(f"coupling_fraction must be in [0, 1], got {self.coupling_fraction!r}")
        if not (isinstance(self.min_fragment_voxels, int) and self.min_fragment_voxels >= 1):
            raise ValueError(f"min_fragment_voxels must be an int >= 1, got {self.min_fragment_voxels!r}")
        f = self.min_fragment_fraction
        if not (isinstance(f, (int, float)) and math.isfinite(f) and 0.0 < f < 0.5):
            raise ValueError(f"min_fragment_fraction must be in (0, 0.5), got {f!r}")
        d = self.min_fragment_size
        if d is not None and not (isinstance(d, (int, float)) and math.isfinite(d) and d > 0.0):
            raise ValueError(f"min_fragment_size must be None or a finite positive length in m, got {d!r}")
        r = self.resample_voxels
        if r is not None and not (isinstance(r, (int, float)) and not isinstance(r, bool) and math.isfinite(r)
                                  and 1.0 <= r <= 64.0):
            raise ValueError(f"resample_voxels must be None or a number of voxels across in [1, 64], got {r!r}")
        if self.fines not in _fn.FINES_MODES:
            raise ValueError(f"fines must be one of {_fn.FINES_MODES}, got {self.fines!r}")
        if not (isinstance(self.n_angles, int) and self.n_angles >= 1):
            raise ValueError(f"n_angles must be an int >= 1, got {self.n_angles!r}")
        if self.sheet_smoothing > 0.25:
            raise ValueError(
                f"sheet_smoothing is a fraction of the grain's diameter, at most 0.25, got {self.sheet_smoothing!r}"
            )
        if self.cost not in COSTS:
            raise ValueError(f"cost must be one of {COSTS}, got {self.cost!r}")
        if self.field_loads not in FIELD_LOADS:
            raise ValueError(f"field_loads must be one of {FIELD_LOADS}, got {self.field_loads!r}")
        pc = tuple(self.cost_percentiles)
        if len(pc) != 2 or not all(isinstance(x, (int, float)) for x in pc) or not (0.0 <= pc[0] < pc[1] <= 100.0):
            raise ValueError(f"cost_percentiles must be (lo, hi) with 0 <= lo < hi <= 100, got {self.cost_percentiles!r}")

    def minimum_fragment(self, voxel_size, original_volume):
        """The :class:`~idem_yade.breakage.fragment.MinimumFragment` of a grain of this image
        resolution (m) descended from an original grain of ``original_volume`` (m³)."""
        floor = 1 if self.resample_voxels is not None else self.min_fragment_voxels
        return _fg.minimum_fragment(voxel_size, original_volume=original_volume, fraction=self.min_fragment_fraction,
                                    size=self.min_fragment_size, floor_voxels=floor)

    def initial_strengths(self, n):
        """(n,) σ_B of n new grains: ``strength`` each, or Weibull draws if ``random_strength``."""
        if self.random_strength:
            return _st.sample_weibull_strength(self.strength, self.weibull_m, int(n), seed=self.seed)
        return np.full(int(n), float(self.strength))


@dataclass(frozen=True)
class CriterionCheck:
    """Result of :func:`check_criterion`: the stresses and whether the grain may break."""

    failed: bool
    stresses: _st.StressState
    strength: float
    reason: str


@dataclass(frozen=True)
class BreakResult:
    """Outcome of :func:`break_particle`.

    Attributes
    ----------
    broken : bool
    reason : str
        Why not (or "broken: <mechanism> into n fragments").
    stresses : StressState
        World-frame stress of the parent (Eqs. 10–12), Pa.
    strength : float
        σ_B used, Pa.
    couples : tuple of (int, int)
        Patch index pairs that produced a sheet.
    paths : tuple of fracture.Path
        One per couple (voxels index the parent's ``mask``; points in its grid frame).
    path_points : tuple of (N, 3) float64
        The same paths in the world frame, m.
    sheets : tuple of fracture.Sheet
        One per couple, in the parent's grid frame (see :meth:`to_world`).
    mechanism : str
        "splitting", "chipping", "fragmentation", "comminution" or "none".
    fragments : tuple of fragment.Fragment
        Empty unless broken; empty too when the whole grain is comminuted.
    fines : fragment.FinesPart or None
        What leaves as fines (the whole grain when comminuted, chips below the minimum
        fragment otherwise); None when nothing does.
    minimum : fragment.MinimumFragment or None
        The minimum fragment applied (None before the criterion is met).
    timings : dict
        Seconds per stage (``STAGES``).
    grid_rotation, grid_translation : (3, 3), (3,) float64
        ``world = grid_rotation @ x_grid + grid_translation`` for the parent.
    loads : fracture.Loads or None
        The point loads the fields were built from, one per patch (zero forces
        included), in the parent's grid frame, each inside the grain; None when the
        grain stopped before the fracture stage.
    field_members : tuple of tuple of int
        Per sheet, the loads (indices into ``loads``) whose Boussinesq fields make its
        cost.
    rebroken : int
        How many pieces broke again in the same event (``BreakageConfig.cascade``);
        their sheets, paths and couples follow the parent's, their loads are appended
        to ``loads`` (the couples index the whole), all in the parent's grid frame,
        which fragments share.
    """

    broken: bool
    reason: str
    stresses: _st.StressState
    strength: float
    couples: tuple = ()
    paths: tuple = ()
    path_points: tuple = ()
    sheets: tuple = ()
    mechanism: str = "none"
    fragments: tuple = ()
    fines: _fg.FinesPart | None = None
    minimum: _fg.MinimumFragment | None = None
    timings: dict = field(default_factory=dict)
    grid_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    grid_translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    loads: _fr.Loads | None = None
    field_members: tuple = ()
    rebroken: int = 0

    def to_world(self, points_grid):
        """(..., 3) points in the parent's grid frame → world frame, m."""
        return np.asarray(points_grid, dtype=np.float64) @ self.grid_rotation.T + self.grid_translation

    def event(self, *, step, time, parent, fragment_ids=()):
        """The breakage event record of docs/design.md §5 as a plain dict (for the output layer).

        Keys: step, time, parent, fragments (ids given by the engine), masses (kg),
        sigma_v, sigma_T, strength (Pa), couples, mechanism, broken, reason, fines_mass
        (kg), min_fragment_volume (m³, NaN if none applied), min_fragment_limit
        ("fraction", "size", "voxels" or "").
        """
        mf = self.minimum
        return {
            "step": int(step),
            "time": float(time),
            "parent": parent,
            "fragments": tuple(fragment_ids),
            "masses": tuple(f.mass for f in self.fragments),
            "sigma_v": float(self.stresses.von_mises),
            "sigma_T": float(self.stresses.tresca),
            "strength": float(self.strength),
            "couples": tuple(self.couples),
            "mechanism": self.mechanism,
            "broken": bool(self.broken),
            "reason": self.reason,
            "fines_mass": 0.0 if self.fines is None else float(self.fines.mass),
            "min_fragment_volume": math.nan if mf is None else float(mf.volume),
            "min_fragment_limit": "" if mf is None else mf.limit,
        }


def _vec3(name, value):
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be a finite 3-vector, got {np.asarray(value).tolist()!r}")
    return v


def _rotation(rot):
    r = np.asarray(rot, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ValueError(f"rot must be a finite 3×3 rotation matrix, got shape {r.shape}")
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > 1e-6 or np.linalg.det(r) < 0:
        raise ValueError(f"rot must be a proper rotation (RᵀR = I, det = +1); max |RᵀR − I| = {err:.3g}")
    return r


def _pairs(name_p, points, name_f, forces):
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(forces, dtype=np.float64)
    if p.size == 0 and f.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name_p} must have shape (P, 3), got {p.shape}")
    if f.shape != p.shape:
        raise ValueError(f"{name_f} must have the shape of {name_p} {p.shape}, got {f.shape}")
    for name, a in ((name_p, p), (name_f, f)):
        bad = ~np.all(np.isfinite(a), axis=1)
        if np.any(bad):
            k = int(np.argmax(bad))
            raise ValueError(f"{name} must be finite; {name}[{k}] = {a[k].tolist()}")
    return p, f


def _radii(radii, n):
    r = np.asarray(radii, dtype=np.float64)
    if r.ndim == 0:
        r = np.full(n, float(r))
    if r.shape != (n,) or not np.all(np.isfinite(r)) or np.any(r < 0.0):
        raise ValueError(f"patch_radii must be {n} finite lengths >= 0 (m) or one, got {np.asarray(radii).tolist()!r}")
    return r


def _check_loads(particle, pos, rot, loads):
    """The loads of :func:`break_particle`, checked: finite, and each point near the grain's surface.

    ``loads`` is ``[(points name, points, forces name, forces), ...]`` (world frame, m
    and N); returns the ``(points, forces)`` arrays in that order. A point farther
    outside the grain than :data:`LOAD_TOLERANCE` of its diameter (at least two voxels)
    is refused, naming the row, its distance and the tolerance, and saying so when the
    points would lie on the grain in its body frame instead of the world frame.
    """
    tol = max(LOAD_TOLERANCE * particle.equivalent_diameter, 2.0 * particle.voxel_size)
    out = []
    for name_p, points, name_f, forces in loads:
        p, f = _pairs(name_p, points, name_f, forces)
        out += [p, f]
        if p.shape[0] == 0:
            continue
        body = (p - pos) @ rot  # world -> body frame
        d, _ = particle.distance(body)
        outside = -d
        beyond = d < -1e29  # beyond the field's grid: the distance to the nearest surface node
        if np.any(beyond):
            from scipy.spatial import cKDTree

            outside[beyond] = cKDTree(particle.nodes).query(body[beyond])[0]
        far = outside > tol
        if np.any(far):
            k = int(np.argmax(far))
            msg = (f"{name_p}[{k}] = {p[k].tolist()} m is {outside[k]:.3g} m outside the grain's surface (tolerance "
                   f"{tol:.3g} m: {LOAD_TOLERANCE:g} of its diameter {particle.equivalent_diameter:.3g} m, at least "
                   f"2 voxels); {name_p} are world-frame points, and the grain's centroid is at pos = {pos.tolist()}")
            d_body, _ = particle.distance(p[far])
            if np.all(d_body > -tol):
                msg += ("; these points lie on the grain in its body frame: give world points "
                        "(pos + rot @ point_body)")
            raise ValueError(msg)
    return out


def _strength(strength, config):
    s = config.strength if strength is None else float(strength)
    if not (math.isfinite(s) and s > 0.0):
        raise ValueError(f"strength must be a finite positive stress (Pa), got {strength!r}")
    return s


def _stress_reason(state, s, criterion):
    return (
        f"stress below criterion '{criterion}' (σ_v={state.von_mises:.4g} Pa, σ_T={state.tresca:.4g} Pa, "
        f"σ_B={s:.4g} Pa)"
    )


def check_criterion(particle, *, pos, points, forces, strength=None, config=None):
    """Stress (Eqs. 10–12) and breakage criterion only: the cheap check.

    Parameters
    ----------
    particle : ImageParticle
        Gives the volume.
    pos : (3,) float
        World centroid, m.
    points, forces : (K, 3) float
        World points and forces on the particle (node forces, or contact patches), m, N.
    strength : float or None
        σ_B, Pa; None → ``config.strength``.
    config : BreakageConfig or None

    Returns
    -------
    CriterionCheck
    """
    config = BreakageConfig() if config is None else config
    s = _strength(strength, config)
    p, f = _pairs("points", points, "forces", forces)
    state = _st.stress_state(p, f, _vec3("pos", pos), particle.volume)
    failed = _st.criterion_met(state, s, config.criterion)
    reason = "criterion met" if failed else _stress_reason(state, s, config.criterion)
    return CriterionCheck(failed=failed, stresses=state, strength=s, reason=reason)


def break_particle(
    particle,
    *,
    pos,
    rot,
    vel,
    angvel,
    patch_points,
    patch_forces,
    node_points=None,
    node_forces=None,
    patch_radii=None,
    strength=None,
    original_volume=None,
    config=None,
):
    """Break one grain if its stress exceeds its strength (Algorithm 1).

    Stages: stress and criterion (Eqs. 10–12, from the node forces, or the patches when
    no nodes are given) → couples of patches → per couple the Boussinesq field (Eq. 13),
    inverted cost, Dijkstra path and fracture sheet (Eq. 14) → side codes, 26-connected
    labelling and merging of pieces below the minimum fragment (Eq. 15) → new particles
    (§2.2.3, Eq. 16).

    The minimum fragment (``config.minimum_fragment``) decides what a failing grain
    becomes when it is small:

    - smaller than twice the minimum, it cannot be cut into two pieces above it: it is
      **comminuted** — no fragment, the whole grain leaves as fines
      (mechanism "comminution");
    - otherwise the sheets cut it and pieces below the minimum join their neighbours;
      when that leaves one piece, the sheets cut off only chips below the minimum: the
      largest raw piece stays a grain and the chips leave as fines (mechanism
      "chipping"); when every raw piece is below the minimum, the grain is comminuted.

    With ``config.cascade``, the fragments are then checked at once under their share of
    the patches (each patch's disc shared by the area on each fragment) and
    those that fail and can be cut break in the same event (:data:`CASCADE_DEPTH`
    generations at most): the result lists the last generation's fragments, all the
    sheets, and the fines of every generation.

    Parameters
    ----------
    particle : ImageParticle
    pos : (3,) float
        World position of the centroid, m.
    rot : (3, 3) float
        Body → world rotation.
    vel, angvel : (3,) float
        World velocity (m/s) and angular velocity (rad/s).
    patch_points, patch_forces : (P, 3) float
        One row per contact spot (a connected patch of contact nodes:
        :meth:`~idem_yade.mechanics.contact.ContactResult.patches`): its location
        (force-weighted mean of its nodes) in the world, m, and its total force **on
        this particle**, N. Finite, each point within :data:`LOAD_TOLERANCE` of the
        grain's diameter (at least two voxels) outside its surface, placed at
        ``pos``/``rot``. Each becomes one point load, moved inside the grain if it lies
        outside.
    node_points, node_forces : (K, 3) float or None
        Per-node points and forces for Eq. 10 (checked as the patches); None → the
        patches.
    patch_radii : (P,) float, float or None
        Radius of each patch (the spread of its nodes), m: Eq. 13's r is clipped
        below at it. None → one voxel; smaller values are raised to one voxel.
    strength : float or None
        σ_B of this grain, Pa; None → ``config.strength``.
    original_volume : float or None
        Volume of the original grain this one descends from, m³ (for the minimum
        fragment as a fraction of it); None → this grain's own volume.
    config : BreakageConfig or None

    Returns
    -------
    BreakResult

    Raises
    ------
    ValueError
        A non-finite or misshapen pose, velocity, point or force, or a load point too
        far outside the grain (naming the row, its distance and the tolerance).
    """
    return _break(particle, pos=pos, rot=rot, vel=vel, angvel=angvel, patch_points=patch_points,
                  patch_forces=patch_forces, node_points=node_points, node_forces=node_forces,
                  patch_radii=patch_radii, strength=strength, original_volume=original_volume, config=config,
                  depth=0)


def _break(particle, *, pos, rot, vel, angvel, patch_points, patch_forces, node_points, node_forces, patch_radii,
           strength, original_volume, config, depth):
    """:func:`break_particle` at generation ``depth`` of a cascade (0: the grain the engine checks)."""
    config = BreakageConfig() if config is None else config
    t0 = time.perf_counter()
    timings = dict.fromkeys(STAGES, 0.0)
    pos = _vec3("pos", pos)
    rot = _rotation(rot)
    vel = _vec3("vel", vel)
    angvel = _vec3("angvel", angvel)
    s = _strength(strength, config)
    loads = [("patch_points", patch_points, "patch_forces", patch_forces)]
    if node_points is not None or node_forces is not None:
        loads.append(("node_points", node_points, "node_forces", node_forces))
    pp, pf, *nodes = _check_loads(particle, pos, rot, loads)
    npts, nfor = nodes if nodes else (pp, pf)

    state = _st.stress_state(npts, nfor, pos, particle.volume)
    g_rot = rot @ particle.axes.T  # grid → world rotation
    g_trans = pos - g_rot @ particle.centroid
    common = dict(stresses=state, strength=s, grid_rotation=g_rot, grid_translation=g_trans, timings=timings)

    def no_break(reason, **extra):
        timings["total"] = time.perf_counter() - t0
        log.debug("no break: %s", reason)
        return BreakResult(broken=False, reason=reason, **common, **extra)

    failed = _st.criterion_met(state, s, config.criterion)
    timings["stress"] = time.perf_counter() - t0
    if not failed:
        return no_break(_stress_reason(state, s, config.criterion))
    loaded = np.linalg.norm(pf, axis=1) > 0.0
    if int(loaded.sum()) < 2:
        return no_break(f"fewer than two contacts ({int(loaded.sum())} with a non-zero force)")
    v0 = particle.volume if original_volume is None else float(original_volume)
    minimum = config.minimum_fragment(particle.voxel_size, v0)
    common["minimum"] = minimum

    def comminuted(why, **extra):
        fines = _fg.fines_of_pieces(particle, particle.voxel_centres("grid"), pos=pos, rot=rot, vel=vel,
                                    angvel=angvel, max_voxels=minimum.voxels)
        timings["total"] = time.perf_counter() - t0
        log.info("comminution: %s; minimum fragment %s", why, minimum.describe())
        return BreakResult(broken=True, reason=f"comminuted: {why}", mechanism="comminution", fines=fines,
                           **common, **extra)

    if particle.n_voxels < 2 * minimum.voxels:
        return comminuted(
            f"{particle.n_voxels} voxels ({particle.volume:.4g} m³) < 2 × the minimum fragment, {minimum.describe()}"
        )

    # world → the particle's grid frame
    to_grid_rot = g_rot.T
    cp = (pp - g_trans) @ to_grid_rot.T
    cf = pf @ to_grid_rot.T
    h = particle.voxel_size

    candidates = _fr.couple_contacts(pf, fraction=config.coupling_fraction)
    if not candidates:
        return no_break(f"no contact within the coupling fraction {config.coupling_fraction} of the strongest")
    t = time.perf_counter()
    grain = _fr.GrainVoxels.from_particle(particle)
    radii = None if patch_radii is None else _radii(patch_radii, pp.shape[0])
    loads = _fr.Loads.inside(grain, cp, cf, radii)
    snapped = _fr.snap_to_grain(grain, loads.points)
    couples = []
    for i, j in candidates:
        if np.all(snapped[i] == snapped[j]) or np.linalg.norm(loads.points[i] - loads.points[j]) < h:
            continue
        couples.append((i, j))
    timings["field"] += time.perf_counter() - t
    common["loads"] = loads
    if not couples:
        return no_break("contact points coincide (no couple of distinct contact voxels)")
    in_couple = {k for c in couples for k in c}
    free = [k for k in np.flatnonzero(loaded) if k not in in_couple]
    smoothing = config.sheet_smoothing * particle.equivalent_diameter

    paths, sheets, used, members_used = [], [], [], []
    for i, j in couples:
        t = time.perf_counter()
        if config.field_loads == "all":
            members = tuple(int(k) for k in np.flatnonzero(loaded))
        else:
            members = (i, j, *(int(k) for k in free))
        if config.cost == "uniform":
            cost = _fr.Cost.uniform(grain, epsilon=config.epsilon)
        else:
            cost = _fr.Cost.stress(grain, loads.subset(members), epsilon=config.epsilon,
                                   percentiles=config.cost_percentiles)
        t1 = time.perf_counter()
        timings["field"] += t1 - t
        path = _fr.fracture_path(grain, cost, loads.points[[i, j]])
        t2 = time.perf_counter()
        timings["dijkstra"] += t2 - t1
        if path is None:
            continue
        sheet = _fr.fracture_sheet(
            grain,
            path.points,
            cost,
            n_angles=config.n_angles,
            penalty=config.flatness_penalty,
            smoothing=smoothing,
        )
        timings["sheet"] += time.perf_counter() - t2
        paths.append(path)
        sheets.append(sheet)
        used.append((i, j))
        members_used.append(members)
    extra = dict(
        couples=tuple(used),
        paths=tuple(paths),
        path_points=tuple(p.points @ g_rot.T + g_trans for p in paths),
        sheets=tuple(sheets),
        field_members=tuple(members_used),
    )
    if not sheets:
        return no_break("no fracture path between the contacts", **extra)

    t = time.perf_counter()
    codes = _fg.sheet_codes(grain.points, sheets)
    labels, _ = _fg.label_pieces(grain.mask, codes)
    n_raw = int(labels.max())
    raw = labels
    labels = _fg.merge_small(raw, minimum.voxels)
    n_pieces = int(labels.max())
    fines = None
    timings["split"] = time.perf_counter() - t
    if n_pieces < 2:
        if n_raw < 2:
            return no_break("sheet does not separate the grain (one side is empty)", **extra)
        sizes = np.bincount(raw.ravel(), minlength=n_raw + 1)[1:]
        if sizes.max() < minimum.voxels:
            return comminuted(f"the sheets cut it into {n_raw} pieces, all below the minimum fragment, "
                              f"{minimum.describe()}", **extra)
        # chips below the minimum: the largest raw piece stays, the chips leave as fines
        keep = int(np.argmax(sizes)) + 1
        fines = _fg.fines_of_pieces(particle, grain.to_grid(np.argwhere((raw > 0) & (raw != keep))), pos=pos,
                                    rot=rot, vel=vel, angvel=angvel, max_voxels=minimum.voxels)
        labels = (raw == keep).astype(np.int32)
        log.info("chipping into fines: %d of %d voxels are below the minimum fragment, %s", fines.n_voxels,
                 particle.n_voxels, minimum.describe())

    t = time.perf_counter()
    try:
        frags = _fg.make_fragments(
            particle, grain, labels, pos=pos, rot=rot, vel=vel, angvel=angvel, strength=s, weibull_m=config.weibull_m,
            allow_partial=fines is not None, resample_voxels=config.resample_voxels,
        )
    except _fg.UnresolvedPiece as exc:  # what is left is thinner than this image resolves: all of it is fines
        return comminuted(f"what the sheets leave cannot be resolved at this voxel size: {exc}", **extra)
    timings["particles"] = time.perf_counter() - t
    mech = _fg.mechanism([f.mass for f in frags], particle.mass, fines_mass=0.0 if fines is None else fines.mass)
    timings["total"] = time.perf_counter() - t0
    log.info(
        "breakage: %s into %d fragments (σ_v=%.4g Pa, σ_T=%.4g Pa)", mech, len(frags), state.von_mises, state.tresca
    )
    what = f"{len(frags)} fragments" + ("" if fines is None else f" and fines ({fines.n_voxels} voxels)")
    res = BreakResult(
        broken=True,
        reason=f"broken: {mech} into {what}",
        mechanism=mech,
        fragments=frags,
        fines=fines,
        **common,
        **extra,
    )
    if config.cascade and depth < CASCADE_DEPTH:
        res = _cascade(res, particle, grain, pp, pf, radii, original_volume=v0, config=config, depth=depth)
    return res


#: Sample points per unit disc of a patch (a square lattice of this many steps across)
#: when its force is shared among the fragments it straddles.
PATCH_SAMPLES = 21


def _disc_samples(point, force, radius, n=PATCH_SAMPLES):
    """(m, 3) points of a disc of ``radius`` about ``point`` in the plane ⟂ ``force`` (world, m): a square lattice."""
    q = np.linalg.norm(force)
    e = force / q if q > 0.0 else np.array([0.0, 0.0, 1.0])
    t = np.array([1.0, 0.0, 0.0]) if abs(e[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(e, t)
    u /= np.linalg.norm(u)
    v = np.cross(e, u)
    x = np.linspace(-1.0, 1.0, n)
    xx, yy = np.meshgrid(x, x, indexing="ij")
    keep = xx**2 + yy**2 <= 1.0
    return point + radius * (xx[keep, None] * u + yy[keep, None] * v)


def _fragment_loads(res, grain, pp, pf, radii):
    """Per fragment of ``res``: its share of the parent's patches, as the loads of :func:`_break`.

    A patch is a disc of contact of its radius (at least a voxel, as Eq. 13 reads it)
    about its point, in the plane normal to its force, with a uniform pressure. The
    disc is sampled on a lattice (:data:`PATCH_SAMPLES` across, whatever the voxel size)
    and each sample goes to the fragment on its side of the sheets
    (:func:`~idem_yade.breakage.fragment.fragment_of_points` with the sheets; samples on
    voxels that left as fines are dropped). A fragment's share of the patch is the fraction of the
    samples on it: force that fraction of the patch's, point their mean, radius their
    spread ``√(2 ⟨|p − p̄|²⟩)`` (the radius of a uniform disc). A patch that a sheet cuts
    through its middle is thus shared about evenly, as its pressure is — not by the few
    contact nodes on each side, whose number depends on the resolution. Yields
    ``(k, points, forces, radii)`` for each fragment with two loaded patches or more.
    """
    h = grain.voxel_size
    shares = {}
    for q in np.flatnonzero(np.linalg.norm(pf, axis=1) > 0.0):
        r = h if radii is None else max(float(radii[q]), h)
        disc = _disc_samples(pp[q], pf[q], r)
        owner = _fg.fragment_of_points(grain, res.fragments, (disc - res.grid_translation) @ res.grid_rotation,
                                       sheets=res.sheets)
        for k in np.unique(owner[owner >= 0]):
            on = disc[owner == k]
            c = on.mean(axis=0)
            rad = math.sqrt(2.0 * float(np.mean(np.sum((on - c) ** 2, axis=1))))
            shares.setdefault(int(k), []).append((c, pf[q] * (on.shape[0] / disc.shape[0]), rad))
    for k in sorted(shares):
        if len(shares[k]) >= 2:
            pts, frc, rad = (np.array(x) for x in zip(*shares[k]))
            yield k, pts, frc, rad


def _criterion_stress(state, criterion):
    """The stress (Pa) that ``criterion`` compares with σ_B: the smaller of σ_v and σ_T for
    "both" (both must exceed it), the larger for "either", else the one it names."""
    v, t = float(state.von_mises), float(state.tresca)
    return {"both": min(v, t), "either": max(v, t), "tresca": t, "von_mises": v}[criterion]


def _cascade(res, particle, grain, pp, pf, radii, *, original_volume, config, depth):
    """The fragments of ``res`` that fail at once under their share of the loads, broken in the same event.

    The pieces carry their shares (:func:`_fragment_loads`) of the loads at the instant
    the parent failed: the loads as given, scaled by σ_B / σ_crit ≤ 1 (σ_crit the stress
    the criterion compares with σ_B, :func:`_criterion_stress`; the stress is linear in
    the loads), since the engine checks at intervals and finds a grain somewhat past its
    strength. So whether the pieces fail with it does not depend on the check interval.
    A fragment is checked when it can be cut into two pieces above the minimum fragment
    (at least twice its voxels) and carries two loaded patches or more (its stress,
    Eq. 10, from those patches); one whose stress
    meets the criterion with its own strength (Eq. 16) is replaced by what
    :func:`_break` makes of it (one generation deeper). A fragment that would be
    comminuted is left whole: it is checked again by the engine with the contacts it
    then has. Returns ``res`` itself when nothing broke again.
    """
    minimum = res.minimum
    out = list(res.fragments)
    later = {}
    at_failure = min(1.0, res.strength / _criterion_stress(res.stresses, config.criterion))
    for k, pts, frc, rad in _fragment_loads(res, grain, pp, pf, radii):
        frc = at_failure * frc
        f = res.fragments[k]
        if f.n_voxels < 2 * minimum.voxels:
            continue
        try:
            sub = _break(f.particle, pos=f.pos, rot=f.rot, vel=f.vel, angvel=f.angvel, patch_points=pts,
                         patch_forces=frc, node_points=None, node_forces=None, patch_radii=rad,
                         strength=f.strength, original_volume=original_volume, config=config, depth=depth + 1)
        except ValueError as exc:  # a node share the checks refuse: leave the piece to the engine
            log.debug("cascade: fragment %d of %d not checked: %s", k, len(out), exc)
            continue
        if sub.broken and sub.mechanism != "comminution":
            later[k] = sub
    if not later:
        return res
    frags, fines = [], [res.fines]
    sheets, paths, points, couples, members = (list(res.sheets), list(res.paths), list(res.path_points),
                                               list(res.couples), list(res.field_members))
    loads = [res.loads]
    offset = res.loads.n
    rebroken = len(later)
    for k, f in enumerate(out):
        sub = later.get(k)
        if sub is None:
            frags.append(f)
            continue
        frags.extend(sub.fragments)
        fines.append(sub.fines)
        sheets += sub.sheets
        paths += sub.paths
        points += sub.path_points
        couples += [(i + offset, j + offset) for i, j in sub.couples]
        members += [tuple(m + offset for m in mm) for mm in sub.field_members]
        loads.append(sub.loads)
        offset += sub.loads.n
        rebroken += sub.rebroken
        for stage, t in sub.timings.items():
            res.timings[stage] = res.timings.get(stage, 0.0) + t
    n_moved = _fg.separate_siblings([f.particle for f in frags])
    if n_moved:
        log.debug("cascade: moved %d nodes out of the other generations' fragments", n_moved)
    fine = _fg.merge_fines(fines, res.fines.centroid if res.fines is not None else frags[0].pos)
    fine = None if fine.n_voxels == 0 else fine
    all_loads = _fr.Loads(*(np.concatenate([getattr(ld, a) for ld in loads])
                            for a in ("points", "forces", "radii", "moved", "floor_bound")))
    mech = _fg.mechanism([f.mass for f in frags], particle.mass, fines_mass=0.0 if fine is None else fine.mass)
    what = f"{len(frags)} fragments" + ("" if fine is None else f" and fines ({fine.n_voxels} voxels)")
    log.info("cascade: %d pieces broke again at once; %s into %s", rebroken, mech, what)
    return dataclasses.replace(
        res, reason=f"broken: {mech} into {what} ({rebroken} pieces broke again at once)", mechanism=mech,
        fragments=tuple(frags), fines=fine, sheets=tuple(sheets), paths=tuple(paths), path_points=tuple(points),
        couples=tuple(couples), field_members=tuple(members), loads=all_loads, rebroken=rebroken)
