"""Algorithm 1 around any host: step, check breakage, replace broken grains, record (docs/design.md §5–7).

Contract: :class:`Simulation` drives a *host* — the standalone engine
(:class:`~idem_yade.hosts.standalone.StandaloneHost`) or YADE (:class:`idem_yade.hosts.yade_host.YadeSimHost`) — through
one loop that is the same for both: advance to the next check or output step, record a
snapshot, check every grain in contact against its strength and replace the broken ones
by their fragments (carrying strength, parent and generation forward), and report
progress. A host implements the small :class:`~idem_yade.hosts.base.Host` protocol; everything else here is
shared, so the two engines break grains and write outputs identically.

Past the first fracture (docs/design.md §5, §7): a failing grain that cannot be cut into two
pieces above the minimum fragment is comminuted, and chips below the minimum are fines.
With ``BreakageConfig(fines="bodies")`` the fines stay in the mechanics: the host replaces them by unbreakable fine bodies of
their exact mass (:mod:`idem_yade.breakage.fines`; ``meta["kind"] == "fine"``), which are
never checked for breakage and count in the grading and B_r at their chip's true size.
With ``fines="vanish"`` (the default) they leave instead: their mass, volume, momentum
and energy go to the :class:`Fines` record. Every output row holds the bodies' and the
fines' mass (together the initial mass), the sizes for the grading and B_r, and the
:class:`~idem_yade.results.analysis.EnergyAccount`.

The assembly of a run around this loop (set-up → scene → host → programme → outputs →
checkpoints → resume) is :mod:`idem_yade.runner.assembly`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import time as _time
from dataclasses import dataclass, field

import numpy as np

from .. import _blas
from ..breakage import breaker as _bk
from ..breakage import fines as _fn
from ..hosts.base import views_kinetic_energy
from ..mechanics.contact import spot_link_distance
from ..mechanics.timestep import may_land, next_on_grid as _next_on_grid, reached
from ..particles.frames import matrix_to_quat, quat_to_matrix
from ..results.analysis import EnergyAccount

__all__ = [
    "BreakEvent",
    "Fines",
    "Simulation",
    "node_elastic_energy",
    "contact_elastic_energy",
    "breakage_config",
    "check_steps",
    "interval_seconds",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BreakEvent:
    """One breakage: which grain, into which new ones (none when comminuted), with what stresses.

    ``fines_mass`` (kg) is the fines (below the minimum fragment): the mass of the fine
    bodies ``fine_bodies`` (their ids), or what left with ``fines="vanish"``; ``min_fragment_volume`` (m³) and
    ``min_fragment_limit`` ("fraction", "size" or "voxels") the minimum fragment applied
    and what set it.
    """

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
    fines_mass: float = 0.0
    min_fragment_volume: float = math.nan
    min_fragment_limit: str = ""
    fine_bodies: tuple = ()


def _zero3():
    z = np.zeros(3)
    z.flags.writeable = False
    return z


@dataclass(frozen=True)
class Fines:
    """Material that left the simulation as fines: comminuted grains and chips below the minimum fragment.

    Attributes
    ----------
    mass : float
        kg.
    volume : float
        m³.
    momentum : (3,) float64
        World linear momentum it carried away, kg·m/s.
    kinetic_energy : float
        Kinetic energy of its rigid motion when it left, J.
    elastic_energy : float
        Elastic energy of the contact springs of the comminuted grains when they left, J.
    n_events : int
        Breakages that made fines.
    by_original : dict
        ``{original grain id: kg}``: the fines of each original grain.
    """

    mass: float = 0.0
    volume: float = 0.0
    momentum: np.ndarray = field(default_factory=_zero3)
    kinetic_energy: float = 0.0
    elastic_energy: float = 0.0
    n_events: int = 0
    by_original: dict = field(default_factory=dict)

    @property
    def energy(self):
        """Energy carried away with the fines, J."""
        return self.kinetic_energy + self.elastic_energy

    def add(self, part, *, original=None, elastic_energy=0.0):
        """This record plus a :class:`~idem_yade.breakage.fragment.FinesPart` of original grain
        ``original`` (and its springs' energy, J)."""
        mom = self.momentum + part.momentum
        mom.flags.writeable = False
        by = dict(self.by_original)
        if original is not None:
            by[int(original)] = by.get(int(original), 0.0) + part.mass
        return Fines(mass=self.mass + part.mass, volume=self.volume + part.volume, momentum=mom,
                     kinetic_energy=self.kinetic_energy + part.kinetic_energy,
                     elastic_energy=self.elastic_energy + float(elastic_energy), n_events=self.n_events + 1,
                     by_original=by)


def node_elastic_energy(nodes, stiffness_ratio):
    """Elastic energy of each node spring, J: ``½ F_n δ + ½ |F_t|² / K_t`` (docs/design.md §4).

    The node's normal stiffness is ``K = F_n / δ`` whatever rule set it (per node, or by
    node area), and the tangential one ``K_t = (ks / kn) K``, so the energy follows from
    the forces and overlaps alone. Exact on a wall; between grains the normal force is
    ``k δ |∇D|`` and the kernel's energy ``½ k δ²`` (issue 27), so this reads a
    grain–grain spring's energy within the deviation of ``|∇D|`` from 1 on the re-distanced
    field (1–2 % at a node).

    Parameters
    ----------
    nodes : NodeForces
        Of one body (:meth:`ContactResult.node_forces`).
    stiffness_ratio : float
        ``ks / kn``; 0: no tangential spring.

    Returns
    -------
    (K,) float64
    """
    f = np.asarray(nodes.force, dtype=np.float64)
    n = np.asarray(nodes.normal, dtype=np.float64)
    d = np.asarray(nodes.overlap, dtype=np.float64)
    fn = np.einsum("ij,ij->i", f, n)
    ft = f - fn[:, None] * n
    e = 0.5 * np.abs(fn) * d
    ok = fn > 0.0
    if stiffness_ratio > 0.0 and np.any(ok):
        e[ok] += 0.5 * np.einsum("ij,ij->i", ft[ok], ft[ok]) * d[ok] / (stiffness_ratio * fn[ok])
    return e


def contact_elastic_energy(contacts, ids, stiffness_ratio, *, body=None):
    """Elastic energy stored in the contact springs, J (from a ContactResult with details).

    ``body=None``: all springs of the bodies ``ids`` (a grain–grain spring counted once,
    a grain–wall spring once); ``body=i``: every spring that touches body ``i`` (what
    leaves with it when it is erased). The kernel's own sum
    (``contacts.elastic_energy``, when the contact model gives one) is used for the total.
    """
    if body is None:
        total = getattr(contacts, "elastic_energy", None)
        if isinstance(total, (float, int, np.floating)):
            return float(total)
    if body is not None:
        try:
            return float(node_elastic_energy(contacts.node_forces(body), stiffness_ratio).sum())
        except KeyError:
            return 0.0
    total = 0.0
    for i in ids:
        try:
            nodes = contacts.node_forces(i)
        except KeyError:
            continue
        if nodes.n == 0:
            continue
        weight = np.where(nodes.is_wall, 1.0, 0.5)  # a grain-grain spring appears on both bodies
        total += float(np.sum(weight * node_elastic_energy(nodes, stiffness_ratio)))
    return total


def _spot_points_on_grain(view, patches, nodes):
    """The patches' points, each moved onto the grain where it lies outside it by more than a voxel.

    A spot's point is the force-weighted mean of its nodes; on a concave spot (two
    fragments touching along a curved fracture face) the mean lies outside the grain,
    where no load acts. Such a point is replaced by the spot's node nearest to it (nodes
    of the same neighbour), which lies on the grain's surface within a node overlap.
    """
    pts = np.array(patches.point, dtype=np.float64)
    if pts.shape[0] == 0:
        return pts
    rot = quat_to_matrix(view.quat)
    d, _ = view.particle.distance((pts - view.pos) @ rot)
    out = np.flatnonzero(d < -view.particle.voxel_size)
    for k in out:
        same = np.flatnonzero(nodes.other == patches.other[k])
        if same.size:
            near = same[np.argmin(np.linalg.norm(nodes.point[same] - pts[k], axis=1))]
            log.debug("grain %d: the point of its spot with %d lies %.3g m outside it; the spot's nearest node "
                      "is used", view.id, int(patches.other[k]), -float(d[k]))
            pts[k] = nodes.point[near]
    return pts


def check_steps(value, name="n_steps"):
    """A number of steps as an int >= 0; ValueError naming ``name`` and the value otherwise (NaN, 1.5, -5, True)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer, float, np.floating)):
        raise ValueError(f"{name} must be a whole number of steps >= 0, got {value!r}")
    if isinstance(value, (float, np.floating)) and not (math.isfinite(value) and float(value).is_integer()):
        raise ValueError(f"{name} must be a whole number of steps >= 0, got {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be >= 0 steps, got {value!r}")
    return int(value)


def interval_seconds(name, seconds, steps, dt):
    """An interval in simulated time, s: ``seconds``, or ``steps`` steps of the nominal step ``dt`` (s), converted once.

    Intervals are in simulated time (DESIGN.md §4), so that a change of the step changes
    nothing else; a step count is a way to give one at the nominal step. ValueError names
    ``name`` and the value: both given, neither, a time that is not finite and > 0.
    """
    if seconds is not None and steps is not None:
        raise ValueError(f"give {name}_interval (s) or {name}_every (steps), not both: got {seconds!r} and {steps!r}")
    if seconds is None:
        if steps is None:
            raise ValueError(f"{name}_interval (s) or {name}_every (steps) is needed")
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"{name}_every must be a whole number of steps >= 1, got {steps!r}")
        seconds = int(steps) * float(dt)
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float, np.integer, np.floating)) \
            or not (math.isfinite(float(seconds)) and float(seconds) > 0.0):
        raise ValueError(f"{name}_interval must be a finite time > 0 s, got {seconds!r}")
    return float(seconds)


def breakage_config(setup, **overrides):
    """The :class:`~idem_yade.breakage.breaker.BreakageConfig` of an experiment setup."""
    kw = dict(strength=setup.strength, weibull_m=setup.weibull_modulus,
              min_fragment_fraction=float(getattr(setup, "min_fragment_fraction", 0.005)),
              min_fragment_size=getattr(setup, "min_fragment_size", None),
              min_fragment_voxels=int(getattr(setup, "min_fragment_voxels", 64)), cascade=True,
              resample_voxels=getattr(setup, "resample_voxels", None), fines=getattr(setup, "fines", "vanish"))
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
        Steps to run, when no ``end_time`` is given (with one: the estimate of the progress lines).
    config : BreakageConfig or None
        None: no breakage.
    check_interval, output_interval : float or None, keyword-only
        Simulated time between breakage checks and between time-series rows, s: the checks
        and rows fall on the multiples of these, the step before each shortened to land on
        it (:func:`~idem_yade.mechanics.timestep.land_on`), whatever the step.
    check_every, output_every : int or None, keyword-only
        The same as step counts at the host's nominal step (``host.dt_max``), converted
        once; default 200 and 1000 steps when neither is given.
    recorder : idem_yade.results.output.Recorder or None
    progress : callable(dict) or None
        Called about every ``progress_seconds`` with step, time, n_steps, top-wall
        displacement and force, grain count, steps/s.
    end_time : float or None, keyword-only
        Run until the host's time is this, s, the last step shortened to land on it
        (the experiments pass the top wall's travel time, so that it travels
        ``target_displacement`` exactly, whatever the adaptive step
        (:mod:`idem_yade.mechanics.timestep`) did); None: run ``n_steps`` steps.
    checkpointer : idem_yade.results.checkpoint.Checkpointer or None
        Writes :meth:`get_state` every so often and at SIGINT/SIGTERM (then the run stops
        with :class:`~idem_yade.results.checkpoint.RunInterrupted`), and once more when
        the run is complete. Checkpoints are taken at the check and output steps the loop
        stops at anyway, so they do not change the run.
    run_info : dict or None
        What the run was started with (experiment, setup parameters, engine, options),
        stored in each checkpoint's ``run`` group for :func:`resume`.
    watch_criterion : bool, keyword-only
        Catch the criterion when it is met (issue 28): the host evaluates every grain's
        criterion ratio at every step (from the node forces of that step, in the contact
        kernel) and stops after the first step at which one reaches 1; the breakage check
        runs at that step, whatever ``check_every``. A grain that meets the criterion but
        cannot be broken (:func:`~idem_yade.breakage.breaker.break_particle` refuses: say
        its load is one-sided, as when a plate strikes it) is not watched until the next
        regular check. Needs a host with ``crossing`` (both hosts have it);
        False: only the regular checks, every ``check_every`` steps.

    Attributes
    ----------
    events : list of BreakEvent
    fines : Fines
        What has left as fines so far (saved in the checkpoints' ``fines`` slot).
    unresolved : set of int
        Ids of the grains whose minimum fragment was set by the voxel floor rather than
        by the physical size (the image's resolution limits how they break).
    initial_mass : float
        Mass of the grains at the start, kg; grains + fines equal it at every step.
    min_size : float or None
        Diameter of the smallest minimum fragment of the original grains, m: the finest
        class of the grading (None without breakage).
    rngs : dict
        ``{name: numpy.random.Generator}`` of every random draw the run makes as it goes;
        their states go into the checkpoints (none by default: the loop is deterministic).
    parts : dict
        ``{name: object}`` of helpers whose ``get_state()`` goes into the checkpoints'
        ``parts`` group (e.g. the YADE scripts' summary); the driver that resumes a run
        hands each its ``set_state``.
    """

    def __init__(self, host, n_steps, *, config=None, check_every=None, output_every=None, check_interval=None,
                 output_interval=None, recorder=None, progress=None, progress_seconds=5.0, end_time=None,
                 checkpointer=None, run_info=None, watch_criterion=True):
        n_steps = check_steps(n_steps, "n_steps")
        if end_time is not None and not (math.isfinite(float(end_time)) and float(end_time) >= 0.0):
            raise ValueError(f"end_time must be a finite time >= 0 s, got {end_time!r}")
        dt0 = float(getattr(host, "dt_max", host.dt))  # the nominal step: step counts are converted at it, once
        if check_every is None and check_interval is None:
            check_every = 200
        if output_every is None and output_interval is None:
            output_every = 1000
        self.check_interval = interval_seconds("check", check_interval, check_every, dt0)
        self.output_interval = interval_seconds("output", output_interval, output_every, dt0)
        p = float(progress_seconds)
        if not (math.isfinite(p) and p >= 0.0):
            raise ValueError(f"progress_seconds must be a finite time >= 0 s, got {progress_seconds!r}")
        self.host = host
        self.n_steps = int(n_steps)
        self.end_time = None if end_time is None else float(end_time)
        self._end = None  # the step the loop runs to (no end_time), or an interval's (run_for)
        self._until = None  # run_for: the time an interval ends at, s
        self.config = config
        self.recorder = recorder
        self.progress = progress
        self.progress_seconds = p
        self.checkpointer = checkpointer
        self.run_info = {} if run_info is None else dict(run_info)
        self.rngs = {}
        self.parts = {}
        self._resumed = False
        self._interval = False  # in run_for: the end of the steps is not the end of the run
        self._complete = False
        self._n_events_before = 0  # breakages before the resume
        self.events = []
        self.unresolved = set()
        self.fines = Fines()
        self.timings = {"contact": 0.0, "breakage": 0.0, "output": 0.0}
        self._start_step = host.step
        self._top_start = None
        self._breakage_energy = 0.0
        self._pending = None  # energy bookkeeping of the last check's replacements, settled one step later
        self._floor_warned = False
        self.watch_criterion = bool(watch_criterion) and config is not None and hasattr(host, "crossing")
        self._no_break = set()  # grains that met the criterion but could not be broken: not watched
        self._watch_key = None  # (events, refusals) the watched strengths were made for
        self._watch_strengths = None
        if host.top_wall is not None:
            ids, pos, *_ = host.wall_state()
            self._top_start = pos[list(ids).index(host.top_wall)].copy()
        views = host.bodies()
        for v in views:  # the minimum fragment is a fraction of the original grain's volume
            v.meta.setdefault("original_volume", float(v.particle.volume))
        self.initial_mass = float(sum(v.particle.mass for v in views))
        self.min_size = None
        if config is not None and views:
            self.min_size = min(config.minimum_fragment(v.particle.voxel_size, v.meta["original_volume"]).diameter
                                for v in views)
        params = getattr(getattr(host, "model", None), "params", None)
        kn, ks = getattr(params, "kn", None), getattr(params, "ks", None)
        self._ratio = float(ks) / float(kn) if kn and ks is not None else 1.0

    # ------------------------------------------------------------------ breakage
    def _may_fail(self, contacts, views):
        """Ids of the grains whose stress may meet the criterion: a superset of those that do.

        Strategy: every grain's stress (Eq. 10) at once from the contact records
        (:meth:`~idem_yade.mechanics.contact.ContactResult.stress_tensors`), and its von
        Mises and Tresca stresses; a grain with both below 0.99 of its strength cannot fail
        (whatever the criterion), and only the others get the exact check. This keeps a
        check where nothing breaks cheaper than a step.
        """
        if not views:
            return set()
        rows = dict(zip(contacts.ids.tolist(), range(len(contacts.ids))))
        order = [rows.get(v.id) for v in views]
        if None in order:  # a body the contacts do not know: check them all
            return {v.id for v in views}
        n = len(contacts.ids)
        centroids = np.zeros((n, 3))
        volumes = np.ones(n)
        centroids[order] = [v.pos for v in views]
        volumes[order] = [v.particle.volume for v in views]
        sig = contacts.stress_tensors(centroids, volumes)
        p = np.linalg.eigvalsh(sig)  # ascending
        tresca = 0.5 * (p[:, 2] - p[:, 0])
        mises = np.sqrt(0.5 * ((p[:, 0] - p[:, 1]) ** 2 + (p[:, 1] - p[:, 2]) ** 2 + (p[:, 2] - p[:, 0]) ** 2))
        default = self.config.strength
        strength = np.array([v.meta.get("strength", default) for v in views], dtype=np.float64)
        may = np.maximum(tresca[order], mises[order]) >= 0.99 * strength
        return {v.id for v, m in zip(views, may.tolist()) if m}

    def check_breakage(self):
        """Check every grain in contact; replace the broken ones (erase the comminuted ones). Returns the new events."""
        views = self.host.bodies()
        if not views:
            return []  # everything is fines
        contacts = self.host.contacts()
        if contacts is None or not contacts.has_details:
            raise RuntimeError("breakage check needs the contact details of the last step")
        new_events = []
        ids = [v.id for v in views]
        pending = None
        candidates = self._may_fail(contacts, views)
        for view in views:
            if view.id not in candidates or _fn.is_fine(view.meta):  # fine bodies are unbreakable
                continue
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
            # one load per connected spot of contact, with its patch radius (docs/design.md §5)
            patches = contacts.patches(view.id, link_distance=spot_link_distance(view.particle.node_spacing))
            res = _bk.break_particle(
                view.particle, pos=view.pos, rot=quat_to_matrix(view.quat), vel=view.vel, angvel=view.angvel,
                patch_points=_spot_points_on_grain(view, patches, nodes), patch_forces=patches.force,
                patch_radii=patches.radius,
                node_points=nodes.point, node_forces=nodes.force, strength=strength,
                original_volume=view.meta.get("original_volume"), config=self.config,
            )
            if not res.broken:
                log.info("grain %d meets the criterion but does not break: %s", view.id, res.reason)
                self._no_break.add(view.id)
                continue
            if pending is None:  # the state before the first replacement, for the energy account
                pending = dict(elastic=contact_elastic_energy(contacts, ids, self._ratio),
                               kinetic=views_kinetic_energy(views), fines_elastic=0.0, fines_kinetic=0.0)
            self._report_minimum(view.id, res.minimum)
            as_bodies = self.config.fines == "bodies"
            fines_new = (_fn.fine_bodies(res.fines, parent_id=view.id, meta=view.meta,
                                         siblings=[f.particle for f in res.fragments]) if as_bodies else [])
            if res.fines is not None and not as_bodies:
                springs = 0.0
                if not res.fragments:  # the whole grain leaves: its springs go with it
                    springs = contact_elastic_energy(contacts, ids, self._ratio, body=view.id)
                self.fines = self.fines.add(res.fines, original=view.meta.get("original", view.id),
                                            elastic_energy=springs)
                pending["fines_elastic"] += springs
                pending["fines_kinetic"] += res.fines.kinetic_energy
            if res.fragments:
                self._keep_out(res, view, patches, views)
            gen = int(view.meta.get("generation", 0)) + 1
            frags = [
                dict(
                    particle=f.particle, pos=f.pos, quat=matrix_to_quat(f.rot), vel=f.vel, angvel=f.angvel,
                    meta={"parent": view.id, "generation": gen, "original": view.meta.get("original", view.id),
                          "strength": float(f.strength), "original_volume": view.meta.get("original_volume")},
                )
                for f in res.fragments
            ]
            new_ids = self.host.replace(view.id, frags + fines_new)
            new_ids, fine_ids = tuple(new_ids[:len(frags)]), tuple(new_ids[len(frags):])
            mf = res.minimum
            ev = BreakEvent(
                step=self.host.step, time=self.host.time, parent=view.id, fragments=tuple(new_ids),
                masses=tuple(float(f.mass) for f in res.fragments), sigma_v=float(res.stresses.von_mises),
                sigma_T=float(res.stresses.tresca), mechanism=res.mechanism, n_couples=len(res.couples), result=res,
                fines_mass=0.0 if res.fines is None else float(res.fines.mass),
                min_fragment_volume=float(mf.volume), min_fragment_limit=mf.limit, fine_bodies=fine_ids,
            )
            if ev.mechanism == "comminution":
                log.info("step %d: grain %d comminuted (%.4g kg of fines, %d fine bodies): %s", ev.step, ev.parent,
                         ev.fines_mass, len(fine_ids), res.reason)
            else:
                log.info("step %d: grain %d broke (%s) into %s", ev.step, ev.parent, ev.mechanism, list(new_ids))
            new_events.append(ev)
            if self.recorder is not None:
                self.recorder.record_event(ev.step, ev.time, ev.parent, list(ev.fragments), list(ev.masses),
                                           ev.sigma_v, ev.sigma_T, ev.mechanism, n_couples=ev.n_couples,
                                           fines_mass=ev.fines_mass, min_fragment_volume=ev.min_fragment_volume,
                                           min_fragment_limit=ev.min_fragment_limit)
        if pending is not None:
            pending["kinetic_after"] = self.host.kinetic_energy()
            pending["work_after"] = self.host.energy()
            self._pending = pending
        self.events.extend(new_events)
        return new_events

    def _keep_out(self, res, parent, patches, views):
        """New fracture-face nodes of the fragments out of the walls the parent touched and the grains
        around it (:func:`idem_yade.breakage.fragment.keep_out`): breaking puts no new spring into a contact.

        The grains are every one whose bounding sphere reaches the parent's, not only those it
        has springs with: nodes sample a surface every so often, so two surfaces can overlap
        between them unseen, and a fragment's new node can land in such an overlap.
        """
        from ..breakage.fragment import keep_out

        ids, wpos, wnormal, *_ = self.host.wall_state()
        wall_of = {int(i): k for k, i in enumerate(ids)}
        walls, bodies = [], []
        for other, is_wall in zip(patches.other.tolist(), patches.is_wall.tolist()):
            if is_wall or other in wall_of:
                k = wall_of[int(other)]
                walls.append((wpos[k], wnormal[k]))
        r0 = parent.particle.bounding_radius
        for v in views:
            if v.id != parent.id and np.linalg.norm(v.pos - parent.pos) <= r0 + v.particle.bounding_radius:
                bodies.append((v.particle, v.pos, quat_to_matrix(v.quat)))
        moved = keep_out(res.fragments, parent.particle, walls=walls, bodies=bodies)
        if moved:
            log.debug("grain %d: %d new fracture-face nodes moved out of its neighbours", parent.id, moved)

    def _report_minimum(self, gid, minimum):
        """Log (once per run) what sets the minimum fragment; warn when the voxel floor binds."""
        if minimum.floor_binds:
            self.unresolved.add(gid)
            if not self._floor_warned:
                self._floor_warned = True
                log.warning("step %d: the minimum fragment of grain %d is set by the voxel floor, not by its "
                            "physical size: %s; refine the image to resolve it", self.host.step, gid,
                            minimum.describe())

    def settle_needs_details(self):
        """Whether the step after a replacement needs the contact details for :meth:`_settle_energy`:
        not when the contact model sums the elastic energy itself (``ContactResult.elastic_energy``,
        every step), which is all :func:`contact_elastic_energy` reads for the total."""
        total = getattr(self.host.contacts(), "elastic_energy", None)
        return not isinstance(total, (float, int, np.floating))

    def _settle_energy(self):
        """After a check that replaced grains and one more step: the elastic energy the replacement released.

        Over that one step, the elastic energy changes by the work in minus the kinetic
        energy gained and the dissipation (the account of an ordinary step); what is left
        of the difference between before and after is the replacement's: the springs of
        comminuted grains (counted with the fines) and the rest (lost tangential springs,
        new contacts between fragments), counted as ``breakage``.
        """
        p, self._pending = self._pending, None
        contacts = self.host.contacts()
        if contacts is None or not (contacts.has_details or not self.settle_needs_details()):
            log.debug("no contact details after a breakage: its elastic energy is not measured")
            return
        # (the kernel's sum when it gives one, so no body views: this runs on the step after every breakage)
        ids = [v.id for v in self.host.bodies()] if self.settle_needs_details() else ()
        elastic = contact_elastic_energy(contacts, ids, self._ratio)
        w0, w1 = p["work_after"], self.host.energy()
        d = {k: w1[k] - w0[k] for k in w1}
        friction = 0.0 if math.isnan(d["friction"]) else d["friction"]
        motion = d["wall_work"] + d["gravity_work"] - (self.host.kinetic_energy() - p["kinetic_after"]) \
            - d["damping"] - friction
        elastic_after_replacement = elastic - motion
        released = p["elastic"] - elastic_after_replacement - p["fines_elastic"]
        # the kinetic energy of the pieces is the parent's rigid motion: what else changed is the replacement's too
        released += p["kinetic"] - p["kinetic_after"] - p["fines_kinetic"]
        self._breakage_energy += released

    def energy_account(self):
        """The :class:`~idem_yade.results.analysis.EnergyAccount` now (needs the contact details of the last step)."""
        w = self.host.energy()
        contacts = self.host.contacts()
        views = self.host.bodies()
        if contacts is None:
            elastic = 0.0  # no step yet: the grains start out of contact
        elif contacts.has_details:
            elastic = contact_elastic_energy(contacts, [v.id for v in views], self._ratio)
        else:
            elastic = math.nan
        return EnergyAccount(wall_work=w["wall_work"], gravity_work=w["gravity_work"], elastic=elastic,
                             kinetic=views_kinetic_energy(views), damping=w["damping"], friction=w["friction"],
                             fines=self.fines.energy, breakage=self._breakage_energy)

    def mass_balance(self):
        """``(grains + fines − initial) / initial`` mass, now (0 up to rounding)."""
        m = sum(p.mass for p in self.host.particles().values())
        return (m + self.fines.mass - self.initial_mass) / self.initial_mass if self.initial_mass else 0.0

    # ------------------------------------------------------------------ loop
    def _watch_args(self):
        """The host's ``advance`` arguments of the criterion watch: each grain's strength (made again after
        a breakage), and the criterion; none without the watch."""
        if not self.watch_criterion:
            return {}
        key = (len(self.events), frozenset(self._no_break))
        if key != self._watch_key:
            default = self.config.strength
            self._watch_strengths = {v.id: float(v.meta.get("strength", default)) for v in self.host.bodies()
                                     if v.id not in self._no_break and not _fn.is_fine(v.meta)}
            self._watch_key = key
        return {"strengths": self._watch_strengths, "criterion": self.config.criterion}

    def _record(self, force=False, force_frame=None):
        if self.recorder is None:
            return
        t = _time.perf_counter()
        if force or self.recorder.wants(self.host.step, self.host.time):
            particles = self.host.particles()
            snap = self.host.snapshot()
            metas = {v.id: v.meta for v in self.host.bodies()}  # a fine body counts at its chip's true size
            snap = dataclasses.replace(
                snap, size=np.array([_fn.true_diameter(particles[int(i)], metas.get(int(i))) for i in snap.ids]),
                fine=np.array([_fn.is_fine(metas.get(int(i))) for i in snap.ids], dtype=bool),
                min_size=self.min_size, fines_mass=self.fines.mass, fines_volume=self.fines.volume,
                fines_momentum=self.fines.momentum, fines_by_original=self.fines.by_original,
                energy=self.energy_account().as_dict(),
            )
            self.recorder.record(snap, particles, force=force, force_frame=force_frame)
        self.timings["output"] += _time.perf_counter() - t

    def run(self):
        """Run to ``n_steps``; returns the list of :class:`BreakEvent`. Outputs are flushed as it goes.

        With a :attr:`checkpointer`, SIGINT and SIGTERM write a checkpoint at the next
        check or output step and stop the run with
        :class:`~idem_yade.results.checkpoint.RunInterrupted`.
        """
        ck = self.checkpointer
        # BLAS on one thread (idem_yade._blas): the same trajectory on any number of CPUs
        with ck.signals() if ck is not None else contextlib.nullcontext(), _blas.one_thread():
            return self._run()

    def run_for(self, n, *, until=None):
        """Run ``n`` more steps from the current one, or up to the time ``until`` (s) if that comes first,
        the last step shortened to land on it (one interval of a loading programme,
        :class:`idem_yade.experiments.loading.OedometerRun`); returns the events so far.

        Its last step is a time-series row, but a VTK frame only where one is due (the
        programme calls :meth:`record_now` for its first and last states): an interval's
        end is not the run's.
        """
        self._end = self.host.step + check_steps(n, "n")
        if until is not None and not math.isfinite(float(until)):
            raise ValueError(f"until must be a finite time in s, got {until!r}")
        self._until = None if until is None else float(until)
        self._interval = True
        try:
            return self.run()
        finally:
            self._interval = False
            self._until = None

    def record_now(self):
        """Record the state now: a time-series row and a VTK frame, unless this step has them already."""
        self._record(force=True)

    def _end_time(self):
        """The time the run (or the interval of :meth:`run_for`) ends at, s; None: at a step count."""
        return self._until if self._interval else self.end_time

    def _done(self):
        t_end = self._end_time()
        if self._interval:
            return self.host.step >= self._end or (t_end is not None and reached(self.host.time, t_end))
        return reached(self.host.time, t_end) if t_end is not None else self.host.step >= self._end

    def _run(self):
        host = self.host
        if self._end is None:
            self._end = self._start_step + self.n_steps
        ck = self.checkpointer
        t_start = _time.perf_counter()
        t_last = t_start
        self._step_at_run = host.step
        if ck is not None:
            ck.start(host.step, host.time)
        if not self._resumed and not self._interval:
            self._record(force=True)
        t_end = self._end_time()
        dt_max = float(getattr(host, "dt_max", host.dt))
        while not self._done():
            s, t = host.step, host.time
            # Strategy: the next stop is the first of the next check, the next row and the end, in
            # simulated time; the host shortens the step that would pass it, to land on it
            t_check = _next_on_grid(t, self.check_interval) if self.config is not None else math.inf
            t_out = _next_on_grid(t, self.output_interval)
            target = min(t_check, t_out, math.inf if t_end is None else t_end)
            n = self._end - s if (self._interval or t_end is None) else 2**62
            settle = self._pending is not None
            if settle:
                n = 1  # one step with details: the energy the last replacements released
                want = self.settle_needs_details() or may_land(t, target, dt_max)  # (a check or row after it)
            else:
                want = True  # every stop is a check, a row or the end
            t0 = _time.perf_counter()
            host.advance(n, want_details=want, until=target, **self._watch_args())
            self.timings["contact"] += _time.perf_counter() - t0
            now_t = host.time
            at_end = self._done()
            at_check = self.config is not None and reached(now_t, t_check)
            at_output = reached(now_t, t_out) or at_end
            if self.watch_criterion:
                if at_check:
                    self._no_break.clear()  # a regular check looks at every grain again
                if host.crossing is not None:
                    # a grain met its criterion at this step (its contact details are kept): check it now
                    at_check = True
            if settle:
                self._settle_energy()
            if at_output:
                # an interval's end is a row, but a frame only when one is due (run_for)
                self._record(force=at_end, force_frame=False if self._interval else None)
            if at_check:
                t0 = _time.perf_counter()
                # the new grains appear in the next output row, with their own contacts
                self.check_breakage()
                crossed = host.crossing if self.watch_criterion else None
                if crossed is not None and crossed.body in self.host.particles():
                    # the grain that stopped the run is still whole (the exact check did not break it):
                    # not watched again until the next regular check, so it cannot stop every step
                    self._no_break.add(crossed.body)
                self.timings["breakage"] += _time.perf_counter() - t0
            now = _time.perf_counter()
            if self.progress is not None and (now - t_last >= self.progress_seconds or at_end):
                t_last = now
                self.progress(self._progress_info(self._end_estimate(), now - t_start))
            if ck is not None and not at_end and ck.due(host.step, host.time):
                self.write_checkpoint()
                if ck.requested is not None:
                    from ..results.checkpoint import RunInterrupted

                    raise RunInterrupted(ck.requested, host.step, ck.path)
        self._complete = True
        if ck is not None:
            self.write_checkpoint()  # the finished state: resume says there is nothing left to do
        return self.events

    def _end_estimate(self):
        """The step the run (or interval) ends at: its step count, or the steps to its end time at the step in force."""
        t_end = self._end_time()
        if t_end is None:
            return self._end
        left = max(0, math.ceil((t_end - self.host.time) / float(self.host.dt) - 1e-9))
        return min(self._end, self.host.step + left) if self._interval else self.host.step + left

    def top_displacement(self):
        """Travel of the top wall into the domain since the start, m (NaN without a top wall)."""
        if self._top_start is None:
            return math.nan
        ids, pos, normal, *_ = self.host.wall_state()
        k = list(ids).index(self.host.top_wall)
        return float(np.dot(pos[k] - self._top_start, normal[k]))
    # ------------------------------------------------------------------ checkpoints
    def get_state(self):
        """The whole state of the run between two steps, for :func:`idem_yade.results.checkpoint.write_checkpoint`.

        Parts: ``run`` (:attr:`run_info`), ``simulation`` (this loop), ``host`` (the
        host's ``get_state()``: bodies and particles, walls, contact model, time step),
        ``recorder`` (its ``get_state()``, or None), ``random``, ``fines`` and ``parts``.
        """
        host = self.host
        state = {
            "run": dict(self.run_info),
            "simulation": {
                "start_step": int(self._start_step), "end_step": int(self._start_step + self.n_steps),
                "end": int(self._start_step + self.n_steps if self._end is None else self._end),
                "end_time": self.end_time, "complete": bool(self._complete),
                "check_interval": self.check_interval, "output_interval": self.output_interval,
                "n_events": self._n_events_before + len(self.events), "unresolved": set(self.unresolved),
                "top_start": self._top_start, "config": self.config,
                # the mass balance, the grading and the energy account (issue 12)
                "initial_mass": self.initial_mass, "min_size": self.min_size,
                "breakage_energy": self._breakage_energy, "pending": self._pending,
                "floor_warned": self._floor_warned, "watch_criterion": self.watch_criterion,
                "no_break": set(self._no_break),  # grains not watched until the next regular check
            },
            "host": host.get_state(),
        }
        state["recorder"] = None if self.recorder is None else self.recorder.get_state()
        state["random"] = {
            "numpy_global": tuple(np.random.get_state()),
            "generators": {k: g.bit_generator.state for k, g in self.rngs.items()},
        }
        fines = self.fines
        state["fines"] = fines.get_state() if hasattr(fines, "get_state") else fines
        state["parts"] = {k: v.get_state() for k, v in self.parts.items()}
        return state

    def write_checkpoint(self):
        """Write :meth:`get_state` with the :attr:`checkpointer`; returns the path."""
        if self.checkpointer is None:
            raise RuntimeError("this Simulation has no checkpointer")
        return self.checkpointer.write(self.get_state(), self.host.step, self.host.time)

    @classmethod
    def from_state(cls, host, state, *, recorder=None, progress=None, progress_seconds=5.0, checkpointer=None):
        """The Simulation of a checkpoint's ``state`` over ``host`` (restored from ``state["host"]``).

        :meth:`run` then continues from the checkpoint's step to the run's end, without
        writing the first row again.
        """
        s = state["simulation"]
        if "check_interval" in s:
            cadence = dict(check_interval=s["check_interval"], output_interval=s["output_interval"])
        else:  # a checkpoint of before the intervals were in time: steps of the nominal step
            cadence = dict(check_every=s["check_every"], output_every=s["output_every"])
        self = cls(host, s["end_step"] - s["start_step"], config=s["config"], **cadence, recorder=recorder,
                   progress=progress,
                   progress_seconds=progress_seconds, end_time=s["end_time"], checkpointer=checkpointer,
                   run_info=state.get("run"), watch_criterion=s.get("watch_criterion", True))
        self._start_step = int(s["start_step"])
        self._end = int(s["end"])
        self._top_start = None if s["top_start"] is None else np.array(s["top_start"], dtype=np.float64)
        self.unresolved = set(s["unresolved"])
        self._no_break = set(s.get("no_break", ()))
        self._n_events_before = int(s["n_events"])
        if "initial_mass" in s:  # (the host now holds fragments: these are not recomputed from it)
            self.initial_mass = float(s["initial_mass"])
            self.min_size = None if s["min_size"] is None else float(s["min_size"])
            self._breakage_energy = float(s["breakage_energy"])
            self._pending = s["pending"]
            self._floor_warned = bool(s["floor_warned"])
        self._resumed = True
        rnd = state.get("random") or {}
        if rnd.get("numpy_global") is not None:
            np.random.set_state(tuple(rnd["numpy_global"]))
        for name, st in (rnd.get("generators") or {}).items():
            self.rngs[name] = np.random.Generator(getattr(np.random, st["bit_generator"])())
            self.rngs[name].bit_generator.state = st
        if state.get("fines") is not None:
            if hasattr(self.fines, "set_state"):
                self.fines.set_state(state["fines"])
            else:
                self.fines = state["fines"]
        return self

    @property
    def n_events(self):
        """Breakages of the whole run, before a resume included."""
        return self._n_events_before + len(self.events)

    def _progress_info(self, end, elapsed):
        disp = force = float("nan")
        if self._top_start is not None:
            ids, pos, normal, vel, wf = self.host.wall_state()
            k = list(ids).index(self.host.top_wall)
            disp = float(np.dot(pos[k] - self._top_start, normal[k]))  # along its normal, into the box
            force = float(np.dot(-wf[k], normal[k]))
        done = self.host.step - getattr(self, "_step_at_run", self._start_step)
        n_fine = sum(_fn.is_fine(v.meta) for v in self.host.bodies())  # one pass over the views
        return {
            "step": self.host.step,
            "n_steps": end,
            "time": self.host.time,
            "top_displacement": disp,
            "top_force": force,
            "grains": len(self.host.particles()) - n_fine,
            "fine_bodies": n_fine,
            "breakages": self.n_events,
            "steps_per_second": done / elapsed if elapsed > 0 else float("nan"),
            "eta": (end - self.host.step) * elapsed / done if done > 0 else float("nan"),
        }
