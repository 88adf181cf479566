"""What every host of Algorithm 1 shares: the body view, the host protocol and the snapshot.

Contract: a *host* is an engine that moves bodies and computes contacts — the standalone
engine (:class:`idem_yade.hosts.standalone.StandaloneHost`) or YADE
(:class:`idem_yade.hosts.yade_host.YadeSimHost`). It implements the small :class:`Host`
protocol; :class:`HostBase` turns its ``bodies()``, ``wall_state()`` and ``contacts()``
into an :class:`~idem_yade.results.output.Snapshot` (world frame, SI) the same way for
both.
"""

from __future__ import annotations

import math
import logging
from typing import NamedTuple, Protocol

import numpy as np

from ..results.analysis import kinetic_energy
from ..results.output import Snapshot

__all__ = ["BodyView", "Crossing", "Host", "HostBase", "make_snapshot", "initial_of", "views_kinetic_energy", "refuse_overlaps",
           "overlap_tolerance"]

log = logging.getLogger(__name__)


class BodyView(NamedTuple):
    """What breakage needs of one grain at a check (world frame, SI).

    A named tuple: a check builds one per grain, and a tuple is made in a fifth of the
    time of a frozen dataclass (which sets each field through ``object.__setattr__``).
    """

    id: int
    particle: object
    pos: np.ndarray
    quat: np.ndarray
    vel: np.ndarray
    angvel: np.ndarray
    meta: dict


class Crossing(NamedTuple):
    """The step at which a watched body's criterion ratio passed 1 (:meth:`Host.advance` stopped after it).

    ``step`` and ``time`` (s) are the host's after that step; ``body`` the id, ``ratio``
    its σ_T/σ_B (or σ_v/σ_B, by the criterion) from that step's node forces.
    """

    step: int
    time: float
    body: int
    ratio: float


class Host(Protocol):
    """What :class:`Simulation` needs from an engine."""

    step: int
    time: float
    dt: float  # the step in force, s
    top_wall: int | None
    bottom_wall: int | None

    def wall_state(self):
        """``(ids, point (W, 3), normal (W, 3), velocity (W, 3), force received (W, 3))`` in id order."""

    crossing: Crossing | None  # why the last advance stopped short at a criterion (None: it did not)
    dt_max: float  # the user's step (upper bound of the adaptive one, or the fixed one), s

    def advance(self, n: int, *, want_details: bool, until: float | None = None, strengths: dict | None = None,
                criterion: str = "both") -> int:
        """Run ``n`` steps; keep contact details of the last one if ``want_details``; return the steps done.

        ``until`` (s): fewer steps, up to the one that reaches this time, shortened to land on
        it (:func:`idem_yade.mechanics.timestep.land_on`).

        ``strengths`` (``{id: σ_B, Pa}``): also watch the breakage criterion at every step
        (:meth:`ContactModel.watch <idem_yade.mechanics.contact.ContactModel.watch>`) and
        stop after the first step at which a watched body's ratio reaches 1
        (:data:`idem_yade.mechanics.integrator.RATIO_STOP`), with that step's contact
        details and :attr:`crossing` set.
        """

    def contacts(self):
        """:class:`~idem_yade.mechanics.contact.ContactResult` of the last step (with details)."""

    def bodies(self) -> list:
        """:class:`BodyView` of every grain, current state."""

    def replace(self, parent_id: int, fragments: list) -> list:
        """Remove ``parent_id``, add the fragments (dicts: particle, pos, quat, vel, angvel, meta); return new ids."""

    def snapshot(self):
        """:class:`~idem_yade.results.output.Snapshot` of the current state."""

    def particles(self) -> dict:
        """``{id: ImageParticle}`` of the current grains."""

    def energy(self) -> dict:
        """Work summed over the steps so far, J: ``damping``, ``gravity_work``, ``wall_work``
        (:data:`idem_yade.mechanics.integrator.WORK_TERMS`) and ``friction`` (NaN when the
        contact model does not sum it)."""

    def set_wall_velocity(self, id: int, velocity) -> None:
        """Move wall ``id`` at ``velocity`` (3-vector, m/s) from the next step on (ends a servo)."""

    def set_wall_target(self, id: int, force: float, *, max_speed: float, gain: float = 0.1):
        """Drive wall ``id`` by a servo towards a compressive ``force`` (N), at most ``max_speed`` (m/s)."""

    def wall_work(self) -> dict:
        """``{wall id: work the wall has done on the grains since the start, J}``."""

    def dt_range(self) -> tuple:
        """``(smallest, largest)`` time step since the last call, s."""

    def kinetic_energy(self) -> float:
        """Translational + rotational kinetic energy of the grains now, J."""


# ---------------------------------------------------------------------------------------
# snapshots from plain arrays (both hosts use this)
# ---------------------------------------------------------------------------------------


def make_snapshot(*, step, time, views, wall_ids, wall_pos, wall_normal, wall_vel, wall_force,
                  top_wall, bottom_wall, contacts, initial, dt=None, dt_range=None):
    """Build an :class:`~idem_yade.results.output.Snapshot` from body views, walls and contacts.

    ``initial`` is a dict with ``ids``, ``pos``, ``mass`` of the original grains.
    ``contacts`` is a ContactResult with details, or None. ``dt`` is the step in force
    and ``dt_range`` the ``(smallest, largest)`` step since the previous snapshot, s.
    """

    ids = np.array([v.id for v in views], dtype=np.int64)
    pairs = np.zeros((0, 2), dtype=np.int64)
    cwall = np.zeros(0, dtype=bool)
    cforce = np.zeros((0, 3))
    cpoint = np.zeros((0, 3))
    if contacts is not None and contacts.has_details:
        wall_set = set(int(w) for w in wall_ids)
        rows_p, rows_w, rows_f, rows_x = [], [], [], []
        for v in views:
            try:
                pt = contacts.patches(v.id)
            except KeyError:
                continue
            for k in range(pt.n):
                other = int(pt.other[k])
                is_wall = bool(pt.is_wall[k]) or other in wall_set
                if not is_wall and other < v.id:
                    continue  # each grain pair once, from its smaller id
                rows_p.append((v.id, other))
                rows_w.append(is_wall)
                rows_f.append(pt.force[k])
                rows_x.append(pt.point[k])
        if rows_p:
            pairs = np.array(rows_p, dtype=np.int64)
            cwall = np.array(rows_w, dtype=bool)
            cforce = np.array(rows_f)
            cpoint = np.array(rows_x)
    return Snapshot(
        step=int(step),
        time=float(time),
        ids=ids,
        original_ids=np.array([v.meta.get("original", v.id) for v in views], dtype=np.int64),
        parent_ids=np.array([v.meta.get("parent", -1) for v in views], dtype=np.int64),
        generation=np.array([v.meta.get("generation", 0) for v in views], dtype=np.int64),
        mass=np.array([v.particle.mass for v in views]),
        inertia=np.array([v.particle.inertia for v in views]).reshape(-1, 3),
        pos=np.array([v.pos for v in views]).reshape(-1, 3),
        quat=np.array([v.quat for v in views]).reshape(-1, 4),
        vel=np.array([v.vel for v in views]).reshape(-1, 3),
        angvel=np.array([v.angvel for v in views]).reshape(-1, 3),
        strength=np.array([v.meta.get("strength", np.nan) for v in views], dtype=np.float64),
        initial_ids=initial["ids"],
        initial_pos=initial["pos"],
        initial_mass=initial["mass"],
        wall_ids=np.asarray(wall_ids, dtype=np.int64),
        wall_pos=np.asarray(wall_pos, dtype=np.float64).reshape(-1, 3),
        wall_normal=np.asarray(wall_normal, dtype=np.float64).reshape(-1, 3),
        wall_force=np.asarray(wall_force, dtype=np.float64).reshape(-1, 3),
        wall_vel=np.asarray(wall_vel, dtype=np.float64).reshape(-1, 3),
        top_wall=top_wall,
        bottom_wall=bottom_wall,
        contact_pairs=pairs,
        contact_wall=cwall,
        contact_force=cforce,
        contact_point=cpoint,
        dt=dt,
        dt_min=None if dt_range is None else dt_range[0],
        dt_max=None if dt_range is None else dt_range[1],
    )


# ---------------------------------------------------------------------------------------
class HostBase:
    """What every host shares: the snapshot, from its ``bodies()``, ``wall_state()`` and ``contacts()``.

    A subclass sets ``top_wall``, ``bottom_wall`` and ``_initial`` (:func:`initial_of`),
    and gives its work accumulator as ``_work()`` (and the contact model's friction
    dissipation as ``_friction()``, if it sums one).
    The snapshot records the step in force (``dt``) and the range of steps since the
    previous snapshot (``dt_range()``, which starts a new range).
    """

    def energy(self):
        from ..mechanics.integrator import WORK_TERMS

        out = {name: float(v) for name, v in zip(WORK_TERMS, self._work())}
        out["friction"] = float(self._friction())
        return out

    def _friction(self):
        """Energy dissipated by Coulomb slip so far, J; NaN when the host does not sum it."""
        return math.nan

    def kinetic_energy(self):
        """Translational + rotational kinetic energy of the grains now, J (from :meth:`bodies`;
        a host with its states in arrays gives it from them)."""
        return views_kinetic_energy(self.bodies())

    def snapshot(self):
        ids, pos, normal, vel, force = self.wall_state()
        dt = getattr(self, "dt", None)
        dt_range = self.dt_range() if hasattr(self, "dt_range") else None
        return make_snapshot(
            step=self.step, time=self.time, views=self.bodies(), wall_ids=ids, wall_pos=pos,
            wall_normal=normal, wall_vel=vel, wall_force=force, top_wall=self.top_wall,
            bottom_wall=self.bottom_wall, contacts=self.contacts(), initial=self._initial,
            dt=dt, dt_range=dt_range,
        )


def views_kinetic_energy(views):
    """Translational + rotational kinetic energy of :class:`BodyView` s, J."""
    if not views:
        return 0.0
    return kinetic_energy(np.array([v.particle.mass for v in views]), np.array([v.particle.inertia for v in views]),
                          np.array([v.quat for v in views]), np.array([v.vel for v in views]),
                          np.array([v.angvel for v in views])).total


def initial_of(views):
    """Ids, positions and masses of the original grains, from their body views."""
    return {
        "ids": np.array([v.meta.get("original", v.id) for v in views], dtype=np.int64),
        "pos": np.array([v.pos for v in views]).reshape(-1, 3),
        "mass": np.array([v.particle.mass for v in views]),
    }


# ---------------------------------------------------------------------------------------
# start-up checks both hosts make
# ---------------------------------------------------------------------------------------


def overlap_tolerance(particles, tolerance=None):
    """Initial overlap tolerated silently, m: ``tolerance``, or a hundredth of the smallest voxel."""
    if tolerance is not None:
        return float(tolerance)
    voxels = [p.voxel_size for p in particles]
    return 0.01 * min(voxels) if voxels else 0.0


def refuse_overlaps(overlaps, tolerance, *, allow_overlap=False):
    """Refuse initial overlaps (ValueError naming the pairs and depths) unless ``allow_overlap`` (then a warning).

    ``overlaps``: :class:`~idem_yade.mechanics.contact.Overlap` list from
    :meth:`ContactModel.overlaps <idem_yade.mechanics.contact.ContactModel.overlaps>`;
    the message is the standalone engine's (:class:`~idem_yade.mechanics.integrator.Engine`).
    """
    if not overlaps:
        return
    lines = [
        f"body {o.a} and {'wall' if o.b_is_wall else 'body'} {o.b}: {o.depth:.3g} m deep ({o.n_nodes} nodes)"
        for o in overlaps[:10]
    ]
    more = len(overlaps) - len(lines)
    text = "; ".join(lines) + (f"; and {more} more" if more > 0 else "")
    if not allow_overlap:
        raise ValueError(
            f"initial overlaps deeper than {tolerance:.3g} m: {text}. Move the bodies apart or pass "
            "allow_overlap=True (the overlap is then released as a repulsion at the first step)"
        )
    log.warning("initial overlaps: %s", text)
