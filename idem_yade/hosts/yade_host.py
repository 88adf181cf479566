"""YADE hosts the simulation: image-based grains as YADE bodies, driven by our node contacts.

Contract: this is the only module of ``idem_yade`` that imports ``yade``; it can only be
imported inside the ``yade`` executable (YADE 2023.02a, Debian). YADE owns the bodies,
the time integration (``NewtonIntegrator``, with its local damping), the walls' motion,
the GUI and its tools; :mod:`idem_yade.mechanics.contact` computes every contact. With
``YadeHost(motion="engine")`` the host moves the grains and walls itself instead (the
standalone engine's integrator, :mod:`idem_yade.mechanics.integrator`) and writes their
states into ``O.bodies``: the standalone engine's trajectory and speed in YADE's loop
(:class:`YadeHost`, docs/yade.md). Units are SI;
YADE's conventions are converted here only:

- a grain is an **aspherical** body whose state is the world placement of its
  :class:`~idem_yade.particles.particle.ImageParticle` (``state.pos`` = centroid,
  ``state.ori`` = body → world, ``state.inertia`` = principal moments, and
  ``state.angMom`` set with ``state.angVel``, which YADE needs, docs/design.md §9);
- its shape is a :class:`yade.wrapper.LevelSet` made from ``-D`` (YADE's fields are
  negative inside) resampled on a grid centred on the centroid and aligned with the
  principal axes, with our surface nodes: it is for the 3D view only;
- every grain and wall has ``mask = 0``, so a YADE collider, if one runs, makes no
  interaction of its own;
- our forces are written as YADE *permanent* forces (``O.forces.setPermF/setPermT``),
  set anew at every step (a force equal to the one written before, as the zero
  force of a grain out of contact, is not rewritten: the host owns its bodies'
  permanent forces, and a script that clears them, ``O.forces.reset()``, must not run
  between its steps), so the same step function works from a ``PyRunner`` in
  ``O.engines`` (``O.run()``, the GUI) and from the faster Python loop
  :meth:`YadeHost.run`; ``O.forces.f(id)`` reads them as usual;
- the states are read in one call for all grains (:func:`_bulk_state_call`), so a
  grain of the host must be erased through it (:meth:`YadeHost.remove`,
  :meth:`YadeHost.replace`), never with ``O.bodies.erase`` behind its back (YADE aborts
  on an erased id).

:class:`YadeSimHost` is the YADE side of :class:`idem_yade.runner.loop.Simulation`
(breakage, outputs); :func:`idem_yade.runner.yade_script.run_script` is what the scripts in
``yade_scripts/`` run.

Step order (both ways): our contact step reads the states left by the previous
``NewtonIntegrator`` pass, writes forces, then ``NewtonIntegrator`` integrates; the
standalone engine (:mod:`idem_yade.mechanics.integrator`) is built to the same order.

Time step (:mod:`idem_yade.mechanics.timestep`, the standalone engine's rule): after
each contact step the host sets ``O.dt`` to the step the ``NewtonIntegrator`` pass that
follows integrates with — ``min(dt, safety × dt_c)`` in the adaptive mode, ``dt_c`` the
critical step of the bodies in contact; a fixed ``dt`` above the stable one is refused by
:meth:`YadeHost.install`, before the first step.
"""

from __future__ import annotations

import logging

import numpy as np

from yade import wrapper as _yw
from yade import Quaternion as _Quaternion, Vector3 as _Vector3

from ..results.analysis import kinetic_energy as _kinetic_energy
from ..results.palette import body_colour
from ._yade_bodies import YADE_NONDIAGONAL_LIMIT, level_set_shape, levelset_mass_properties, particle_body, wall_body
from ._yade_loop import O, HostTimings, YadeHost
from .base import BodyView, Crossing, HostBase, initial_of, overlap_tolerance, refuse_overlaps

__all__ = [
    "YadeHost",
    "YadeSimHost",
    "HostTimings",
    "level_set_shape",
    "levelset_mass_properties",
    "YADE_NONDIAGONAL_LIMIT",
    "particle_body",
    "wall_body",
]

log = logging.getLogger(__name__)


# the host of idem_yade.runner's Algorithm 1, and the scripts' driver
# =======================================================================================


class YadeSimHost(HostBase):
    """The :class:`idem_yade.hosts.base.Host` protocol over a :class:`YadeHost` (YADE's ``O``).

    :class:`idem_yade.runner.loop.Simulation` runs its loop (advance, record, check
    breakage, replace) over this exactly as over
    :class:`idem_yade.hosts.standalone.StandaloneHost`. The scene is copied into ``O.bodies``
    (:meth:`YadeHost.from_scene`, so YADE ids = scene ids in an empty ``O``) and the
    engines are installed; ``advance`` runs :meth:`YadeHost.run`.

    Parameters
    ----------
    scene : idem_yade.mechanics.scene.Scene
    params : ContactParams or None
    shape : {"levelset", "none"}
        Grain shapes in YADE (for the 3D view).
    top_wall, bottom_wall : int or None
        YADE ids; None → the scene's :attr:`~idem_yade.mechanics.scene.Scene.top_wall` and
        ``bottom_wall`` (else the second and first wall in id order, as ``StandaloneHost``).
    allow_overlap : bool
        Start even if grains overlap each other or walls deeper than
        ``overlap_tolerance`` (otherwise ValueError naming the pairs and depths, as the
        standalone engine).
    overlap_tolerance : float or None
        m; None → a hundredth of the smallest voxel.
    allow_large_dt : bool
        Run a fixed ``scene.dt`` above the stable step instead of refusing it
        (:meth:`YadeHost.install`).
    motion : {"newton", "engine"}
        Who moves the grains (:class:`YadeHost`): YADE's ``NewtonIntegrator``, or the
        standalone engine's integrator inside the host, mirrored into YADE.
    mirror_every : int
        Motion ``"engine"``: the states go into ``O.bodies`` every this many steps and at
        the end of every :meth:`advance` (:class:`YadeHost`).
    """

    def __init__(self, scene, *, params=None, shape="levelset", top_wall=None, bottom_wall=None, allow_overlap=False,
                 overlap_tolerance=None, allow_large_dt=False, motion="newton", mirror_every=1):
        if len(O.bodies):
            raise ValueError(f"YadeSimHost needs an empty O.bodies (it holds {len(O.bodies)}): call O.reset() first")
        self.host, self.ids = YadeHost.from_scene(scene, params, shape=shape, allow_large_dt=allow_large_dt,
                                                  motion=motion, mirror_every=mirror_every)
        self.shape = shape
        self.host.install()
        top, bottom = scene.loading_walls()  # the scene's named walls, else the legacy order
        self.top_wall = (None if top is None else self.ids[top]) if top_wall is None else int(top_wall)
        self.bottom_wall = (None if bottom is None else self.ids[bottom]) if bottom_wall is None else int(bottom_wall)
        self.time_offset = 0.0
        self._check_overlaps(allow_overlap, overlap_tolerance)
        self._initial = initial_of(self.bodies())
        self.crossing = None
        self._top_start = None
        if self.top_wall is not None:
            self._top_start = np.array(O.bodies[self.top_wall].state.pos.__getinitargs__())

    def _check_overlaps(self, allow_overlap, tolerance):
        """The standalone engine's start-up check: no grain in another or in a wall (the time step: :meth:`YadeHost.install`)."""
        h = self.host
        m = h.model
        tol = overlap_tolerance(h.particles.values(), tolerance)
        pos, quat, _, _ = h.states()
        wall_pos, _ = h.wall_states()
        refuse_overlaps(m.overlaps(m.ids, pos, quat, wall_pos if wall_pos.shape[0] else None, tolerance=tol), tol,
                        allow_overlap=allow_overlap)

    # ------------------------------------------------------------------ checkpoints
    def get_state(self):
        """The host's whole state for a checkpoint: grains (particles, YADE states, meta), walls, model, offsets.

        Read from YADE exactly (``Vector3``/``Quaternion`` components as doubles), rows in
        the contact model's order; ``next_id`` is the id ``O.bodies`` gives next.
        """
        h = self.host
        h.sync_yade()
        bodies = []
        for i, s in zip(h._id_list, h._states):
            bodies.append(dict(id=i, particle=h.particles[i], pos=np.array(s.pos.__getinitargs__()),
                               quat=np.array(s.ori.__getinitargs__()), vel=np.array(s.vel.__getinitargs__()),
                               angvel=np.array(s.angVel.__getinitargs__()),
                               angmom=np.array(s.angMom.__getinitargs__()), meta=dict(h.meta[i])))
        walls = [dict(id=i, point=np.array(s.pos.__getinitargs__()), normal=np.array(h.walls[i]),
                      velocity=np.array(s.vel.__getinitargs__())) for i, s in zip(h._wall_list, h._wall_states)]
        return {
            "kind": "yade", "step": int(self.step), "time": float(self.time), "dt": float(O.dt),
            "bodies": bodies, "walls": walls, "next_id": len(O.bodies), "iter_offset": int(self.step),
            "time_offset": float(self.time), "top_wall": self.top_wall, "bottom_wall": self.bottom_wall,
            "top_start": self._top_start, "initial": dict(self._initial), "params": h.params,
            "damping": h.damping, "gravity": np.array(h.gravity), "hooks_ran_at": int(h._hooks_ran_at),
            "dt_max": float(h.dt), "timestep": h.timestep, "dt_set": h._dt_set, "allow_large_dt": h.allow_large_dt,
            "dt_warned": getattr(h, "_dt_warned", None),
            "work": h.work.copy(), "friction": float(h.friction),
            # the walls' controls and work (an oedometer's servo and its work account)
            "servos": dict(h._servos), "wall_work": h.wall_work(),
            "model": h.model.get_state(), "motion": h.motion, "mirror_every": h.mirror_every,
        }

    @classmethod
    def from_state(cls, state, *, shape="levelset"):
        """The host of :meth:`get_state`'s state in an empty ``O``: the same ids, states bit for bit, the step count
        and time as offsets (``O.iter`` and ``O.time`` cannot be set: the time goes on to round-off)."""
        if state.get("kind") != "yade":
            raise ValueError(f"this checkpoint's host is {state.get('kind')!r}, not YADE")
        if len(O.bodies):
            raise ValueError(f"resuming needs an empty O.bodies (it holds {len(O.bodies)}): call O.reset() first")
        self = object.__new__(cls)
        self.crossing = None  # (the criterion watch: a host without it would resume with the watch off)
        ts = state["timestep"]
        h = YadeHost(state["params"], dt=state["dt_max"], damping=state["damping"], gravity=state["gravity"],
                     dt_mode=ts.mode, dt_safety=ts.safety, allow_large_dt=True,  # dt was checked at the start
                     motion=state.get("motion", "newton"), mirror_every=state.get("mirror_every", 1))
        walls = {w["id"]: w for w in state["walls"]}
        bodies = {b["id"]: b for b in state["bodies"]}
        for i in range(int(state["next_id"])):
            if i in walls:
                w = walls[i]
                got = h.add_wall(w["point"], w["normal"], w["velocity"])
            elif i in bodies:
                b = bodies[i]
                got = h.add_particle(b["particle"], b["pos"], b["quat"], b["vel"], b["angvel"], angmom=b["angmom"],
                                     meta=b["meta"], shape=shape, color=body_colour(b["meta"], i))
            else:  # an id erased during the run (a grain that broke): YADE never reuses ids
                got = O.bodies.append(_yw.Body())
                O.bodies.erase(got)
            if got != i:
                raise RuntimeError(f"YADE gave id {got} where the checkpoint has {i}")
        for b in state["bodies"]:  # exactly as saved (particle_body normalises the quaternion)
            s = O.bodies[b["id"]].state
            s.pos = _Vector3(*b["pos"].tolist())
            s.ori = _Quaternion(*b["quat"].tolist())
            s.vel = _Vector3(*b["vel"].tolist())
            s.angVel = _Vector3(*b["angvel"].tolist())
            s.angMom = _Vector3(*b["angmom"].tolist())
        for w in state["walls"]:
            s = O.bodies[w["id"]].state
            s.pos = _Vector3(*w["point"].tolist())
            s.vel = _Vector3(*w["velocity"].tolist())
        h._servos = {int(i): sv for i, sv in (state.get("servos") or {}).items()}
        h._work = {int(i): float(w) for i, w in (state.get("wall_work") or {}).items()}
        h._work_arr = np.array([h._work.get(i, 0.0) for i in h._wall_list], dtype=np.float64)
        h.refresh_walls()
        h.timestep = ts  # the rule as it was (its step in force, its range)
        h._next_dt = ts.next
        h.install()
        h.allow_large_dt = bool(state["allow_large_dt"])
        if state.get("dt_warned") is not None:
            h._dt_warned = state["dt_warned"]
        O.dt = state["dt"]
        h._dt_set = state["dt_set"]
        h.iter_offset = int(state["iter_offset"])
        h._hooks_ran_at = int(state["hooks_ran_at"])
        if "work" in state:  # the energy account's sums (issue 12)
            h.work = np.array(state["work"], dtype=np.float64)
            h.friction = float(state["friction"])
        h.model.set_state(state["model"])
        self.host = h
        self.ids = {i: i for i in bodies}
        self.shape = shape
        self.top_wall, self.bottom_wall = state["top_wall"], state["bottom_wall"]
        self.time_offset = float(state["time_offset"])
        self._initial = dict(state["initial"])
        self._top_start = None if state["top_start"] is None else np.array(state["top_start"], dtype=np.float64)
        return self

    def top_displacement(self):
        """Travel of the top wall into the domain since the host was made, m."""
        if self.top_wall is None:
            return float("nan")
        p = np.array(O.bodies[self.top_wall].state.pos.__getinitargs__())
        return float(np.dot(p - self._top_start, self.host.walls[self.top_wall]))

    @property
    def step(self):
        return O.iter + self.host.iter_offset

    @property
    def time(self):
        return O.time + self.time_offset

    @property
    def dt(self):
        """The step in force (the time-step rule's; ``O.dt`` but where a last step was shortened onto a target), s."""
        return float(self.host.timestep.dt)

    @property
    def dt_max(self):
        """The user's step, s: the upper bound of the adaptive step, or the fixed one."""
        return float(self.host.timestep.dt_max)

    def dt_range(self):
        """``(smallest, largest)`` step since the last call, s."""
        return self.host.timestep.take_range()

    def advance(self, n, *, want_details, until=None, strengths=None, criterion="both"):
        """Run ``n`` steps (fewer at ``until`` or when a watched criterion is met: :attr:`crossing`); returns the steps done."""
        self.host.model.watch(strengths, criterion)
        done = self.host.run(int(n), want_details=want_details, until=None if until is None else until - self.time_offset)
        c = self.host.crossing
        self.crossing = None if c is None else Crossing(self.step, self.time, c[1], c[0])
        return done

    def contacts(self):
        return self.host.last

    def bodies(self):
        h = self.host
        particles, meta = h.particles, h.meta
        return [BodyView(i, particles[i], p, q, v, w, meta[i])
                for i, p, q, v, w in zip(h.ids, *(list(a) for a in h.states()))]

    def particles(self):
        return dict(self.host.particles)

    def kinetic_energy(self):
        """Kinetic energy of the grains, J: from one bulk read of their states, no body views."""
        h = self.host
        if not h.ids:
            return 0.0
        pos, quat, vel, angvel = h.states()
        return _kinetic_energy(1.0 / h._inv_mass, h._inertia, quat, vel, angvel).total

    @property
    def model(self):
        """The host's :class:`~idem_yade.mechanics.contact.ContactModel`."""
        return self.host.model

    def _work(self):
        return self.host.work.copy()

    def _friction(self):
        return self.host.friction

    def replace(self, parent_id, fragments):
        """Replace a grain by its fragments, each in its original grain's colour (as the parent; fine bodies
        darker); with none (comminution into vanishing fines) the grain is only erased."""
        original = int(self.host.meta[parent_id].get("original", parent_id))
        pieces = [dict(f, shape=self.shape, color=body_colour(f.get("meta"), original)) for f in fragments]
        return self.host.replace(parent_id, pieces)

    def set_wall_velocity(self, id, velocity):
        """Move wall ``id`` (YADE id) at ``velocity`` (3-vector, m/s) from the next step on."""
        self.host.set_wall_velocity(id, velocity)

    def set_wall_target(self, id, force, *, max_speed, gain=0.1):
        """Servo wall ``id`` towards a compressive ``force`` (N); see :meth:`YadeHost.set_wall_target`."""
        return self.host.set_wall_target(id, force, max_speed=max_speed, gain=gain)

    def wall_work(self):
        """``{wall id: work done on the grains since the start, J}``."""
        return self.host.wall_work()

    def wall_state(self):
        """``(ids, point (W, 3), normal (W, 3), velocity (W, 3), force (W, 3))`` of the walls, in id order."""
        ids = sorted(self.host.walls)
        pos, vel = self.host.wall_states()
        rows = [self.host.wall_ids.index(i) for i in ids]
        force = np.array([self.host.wall_force(i) for i in ids]).reshape(-1, 3)
        normal = np.array([self.host.walls[i] for i in ids]).reshape(-1, 3)
        return ids, pos[rows], normal, vel[rows], force
