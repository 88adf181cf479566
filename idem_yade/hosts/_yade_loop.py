"""The YADE loop: :class:`YadeHost`, our contact engine stepping a YADE simulation (``O``).

Contract: private to :mod:`idem_yade.hosts.yade_host`, which re-exports :class:`YadeHost`
and :class:`HostTimings` (import them from there); imported only inside the ``yade``
executable. The bodies it makes and the bulk traffic of their states are
:mod:`idem_yade.hosts._yade_bodies`.
"""

from __future__ import annotations

import __main__
import gc
import itertools
import logging
import math
import struct
import time

import numpy as np

import yade
from yade import wrapper as _yw
from yade import Quaternion as _Quaternion, Vector3 as _Vector3

from ..mechanics._contact_kernel import F_DISSIPATION, F_DT_CRIT, F_RATIO, N_FPAR
from ..mechanics.contact import ContactModel, ContactParams
from ..mechanics.integrator import RATIO_STOP, WORK_TERMS, _integrate_kernel, step_work
from ..mechanics.timestep import DEFAULT_SAFETY, TimeStep, land_on, may_land, reached
from ..mechanics.scene import _vec3
from ..mechanics.servo import WallServo, servo_speed
from ..results.analysis import kinetic_energy as _kinetic_energy
from ..results.palette import grain_colour
from ._yade_bodies import (_states_kinetic_energy, _FEW, _READ_STATES, _WRITE_STATES, _ZERO, HostTimings, _KernelThread, _rows, _wall_axis,
                           _write, _written_store, particle_body, wall_body)

log = logging.getLogger(__name__)

_chain = itertools.chain.from_iterable

#: The contact step without a ContactResult uses ContactModel's kernel entry and its
#: force buffers, as :mod:`idem_yade.mechanics.integrator` does; the public
#: :meth:`ContactModel.compute` is used when any of these is missing (checked once the
#: model has packed its bodies).
_FAST_ATTRS = ("_run_kernel", "_dirty", "_force", "_torque", "_wall_force", "_info", "_pairs", "_fpar", "_F64_0x3")


O = yade.O
_LABELS = itertools.count()

#: :class:`YadeHost`'s ways of moving the grains
MOTIONS = ("newton", "engine")


#: Motion "engine": a BoundDispatcher gives the bodies their bounds every _BOUNDS_EVERY iterations (False: none)
_BOUNDS, _BOUNDS_EVERY = True, 10


class YadeHost:
    """Our contact engine in a YADE simulation (``O``): grains, walls, step, replacement.

    Parameters
    ----------
    params : ContactParams, optional
        Contact law (paper Table 1 defaults).
    dt : float
        Time step, s; set as ``O.dt`` by :meth:`install`: the upper bound of the step
        (``dt_mode="adaptive"``) or the step (``"fixed"``).
    dt_mode : {"adaptive", "fixed"}, keyword-only
        The time-step rule (:mod:`idem_yade.mechanics.timestep`); the host sets ``O.dt``
        after every contact step.
    dt_safety : float, keyword-only
        In (0, 1]: the fraction of the critical step of the bodies in contact never exceeded.
    allow_large_dt : bool, keyword-only
        Run a fixed ``dt`` above the stable step (warned about) instead of refusing it.
    damping : float
        ``NewtonIntegrator.damping`` (YADE's local damping), in [0, 1).
    gravity : (3,) float
        ``NewtonIntegrator.gravity``, m/s².
    label : str or None
        Label of the ``PyRunner`` that runs :meth:`step`; None → a fresh one.
    motion : {"newton", "engine"}, keyword-only
        Who moves the grains and walls. ``"newton"`` (the default): YADE's
        ``NewtonIntegrator``, from the permanent forces the host writes. ``"engine"``: the
        standalone engine's integrator (:mod:`idem_yade.mechanics.integrator`, YADE's
        ``NewtonIntegrator`` step re-implemented, the same damping and gravity) moves them
        inside the host, which writes the new states into ``O.bodies`` every step in one
        call (``Subdomain.setStateValuesFromIds``) and leaves ``NewtonIntegrator`` out of
        ``O.engines``; in :meth:`run` that write and ``O.step()`` happen while the
        contact kernel of the same state runs on another thread. The trajectory is the
        standalone engine's (the same numba kernels), the step costs about what it costs
        standalone. What differs for a script: the grains' own forces are not written
        to ``O.forces`` (the walls' are), and YADE's ``state.angMom`` of the grains is
        brought up to date at the end of every :meth:`run` (and by :meth:`sync_yade`), not
        at every step. A grain's state changed from a script between runs is read back
        at the start of the next :meth:`run` (:meth:`pull_states` does it at once).
    mirror_every : int, keyword-only
        Motion ``"engine"``: :meth:`run` writes the states into ``O.bodies`` only when
        ``O.iter`` becomes a multiple of this (and at the end of the run, and before
        the hooks); ``O.step()`` still runs every step. 1 (the default): every step.
        More: a cheaper step (the write costs ≈ 0.7 µs a grain), YADE's view of the
        bodies that many steps apart, as a recorder's would be.

    Usage (in a script run by ``yade``)::

        host = YadeHost(ContactParams(), dt=1e-9, damping=0.2)
        bottom = host.add_wall((0, 0, 0), (0, 0, 1))
        top = host.add_wall((0, 0, 2.5e-3), (0, 0, -1), velocity=(0, 0, -0.05))
        g = host.add_particle(particle, pos=(5e-4, 5e-4, 4e-4))
        host.install()          # O.engines = [ForceResetter, PyRunner(step), NewtonIntegrator]
        O.run(1000, True)       # or host.run(1000): the same steps, less overhead
        O.forces.f(top)         # the top wall's force

    Attributes
    ----------
    model : ContactModel
        Holds the particles' shapes and the tangential histories.
    particles : dict
        YADE body id → ImageParticle of every grain.
    meta : dict
        YADE body id → free metadata dict (parent, generation, strength... for breakage).
    last : ContactResult or None
        Result of the latest contact step.
    timestep : TimeStep
        The time-step rule; ``timestep.dt`` is the step of the current ``O.dt``.
    pipeline_min_grains : int
        Motion ``"engine"``: from this many grains on, :meth:`run` writes YADE's states
        while the contact kernel runs on a second thread; below it a step is too short
        for the hand-over between threads (≈ 0.1–0.4 ms here) to pay off.
    """

    #: see the class docstring
    pipeline_min_grains = 200

    def __init__(self, params=None, *, dt=1.0e-9, damping=0.2, gravity=_ZERO, label=None, dt_mode="adaptive",
                 dt_safety=DEFAULT_SAFETY, allow_large_dt=False, motion="newton", mirror_every=1):
        if motion not in MOTIONS:
            raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
        if isinstance(mirror_every, bool) or not isinstance(mirror_every, int) or mirror_every < 1:
            raise ValueError(f"mirror_every must be a whole number of steps >= 1, got {mirror_every!r}")
        if mirror_every > 1 and motion != "engine":
            raise ValueError(f"mirror_every={mirror_every} needs motion='engine' (with 'newton' YADE moves the grains)")
        #: motion ``"engine"``: YADE's bodies get the host's states every this many steps (and at the end of a run)
        self.mirror_every = mirror_every
        #: who moves the bodies: ``"newton"`` (YADE's NewtonIntegrator) or ``"engine"`` (ours, mirrored into YADE)
        self.motion = motion
        self._engine_motion = motion == "engine"
        self._mirror_pending = False  # engine motion: our arrays are a step ahead of O.bodies
        self._yade_behind = False  # engine motion: O.bodies hold an earlier step's states (mirror_every > 1)
        self.params = ContactParams() if params is None else params
        if not isinstance(self.params, ContactParams):
            raise TypeError(f"params must be a ContactParams, got {type(self.params).__name__}")
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a finite positive time in s, got {dt!r}")
        damping = float(damping)
        if not (math.isfinite(damping) and 0.0 <= damping < 1.0):
            raise ValueError(f"damping must be in [0, 1), got {damping!r}")
        self.dt = dt
        self.timestep = TimeStep(dt, mode=dt_mode, safety=dt_safety)
        self.allow_large_dt = bool(allow_large_dt)
        self.damping = damping
        self.gravity = _vec3("gravity", gravity)
        self.label = f"idemContact{next(_LABELS)}" if label is None else str(label)
        if not self.label.isidentifier():
            raise ValueError(f"label must be a Python identifier, got {self.label!r}")
        self.model = ContactModel(self.params)
        self._fast = all(hasattr(self.model, a) for a in _FAST_ATTRS[:2])
        self.particles = {}
        self.meta = {}
        self.walls = {}  # id -> unit normal
        self._result = None
        self._fast_valid = False
        self._hooks = []  # [every, fn]
        self._detail_hooks = []  # every of the hooks that want node details
        #: work of the steps so far (:data:`idem_yade.mechanics.integrator.WORK_TERMS`, J):
        #: local-damping dissipation, gravity's and the walls' work, summed at every step
        #: from the forces written and the velocities read (the standalone engine's sums)
        self.work = np.zeros(len(WORK_TERMS))
        #: energy dissipated by Coulomb slip so far, J (the contact kernel's slip work, every step)
        self.friction = 0.0
        self._stop = False
        self.crossing = None  # (ratio, body id): the step at which a watched criterion passed 1 (run stops after it)
        self._hooks_ran_at = -1
        #: added to ``O.iter`` for the step count of a resumed run (``O.iter`` cannot be set)
        self.iter_offset = 0
        self._engine = None
        self._bounds = None  # engine motion: the BoundDispatcher that gives YADE's bodies their bounds
        self._newton = None
        self._servos = {}  # wall id -> WallServo
        self._work = {}  # wall id -> J
        self._next_dt = self.timestep.next
        self._dt_set = None
        self._until = None  # in run(): the time (O.time's clock, s) a step lands on, shortened (land_on)
        self._landed = False
        self._sync()
        self.timing = False
        self.reset_timings()

    # ------------------------------------------------------------------ bodies
    def add_particle(self, particle, pos=_ZERO, quat=(1.0, 0.0, 0.0, 0.0), vel=_ZERO, angvel=_ZERO, *,
                     angmom=None, meta=None, **body_options):
        """Put ``particle`` into ``O.bodies`` and the contact model; returns its YADE id.

        Arguments as :func:`particle_body` (``shape``, ``spacing``, ``color``,
        ``material`` in ``body_options``); ``meta`` is kept in :attr:`meta`.
        """
        return self.add_particles([dict(particle=particle, pos=pos, quat=quat, vel=vel, angvel=angvel,
                                        angmom=angmom, meta=meta, **body_options)])[0]

    def add_particles(self, pieces, *, _replacing=None):
        """Add several grains at once (one ``O.bodies.append``); returns their ids.

        ``pieces`` is a sequence of dicts with the arguments of :meth:`add_particle`.
        """
        pieces = [dict(p) for p in pieces]
        metas = [p.pop("meta", None) for p in pieces]
        bodies = [particle_body(**p) for p in pieces]
        ids = O.bodies.append(bodies)
        # YADE 2023.02a: a permanent force set on an id beyond the force container's
        # synced size trips an assertion (ForceContainerParallel.cpp:20) at the next
        # sync; a reset that keeps permanent forces resizes the container first. It
        # also clears the non-permanent forces of this step, which only YADE-native
        # contacts of the current step would have put there.
        O.forces.reset(resetAll=False)
        if _replacing is not None:
            # a broken grain's fragments take over its tangential histories
            self.model.replace_body(_replacing, [(i, p["particle"]) for i, p in zip(ids, pieces)])
        else:
            for i, p in zip(ids, pieces):
                self.model.add_body(i, p["particle"])
        for i, p, m in zip(ids, pieces, metas):
            self.particles[i] = p["particle"]
            self.meta[i] = {} if m is None else dict(m)
        self._sync()
        return list(ids)

    def remove(self, id):
        """Erase grain ``id`` from ``O.bodies`` and from the contact model (its histories go too)."""
        id = int(id)
        if id not in self.particles:
            raise KeyError(f"no grain with YADE id {id} in this host (grains: {sorted(self.particles)})")
        O.forces.setPermF(id, _ZERO)
        O.forces.setPermT(id, _ZERO)
        self.model.remove_body(id)
        O.bodies.erase(id)
        del self.particles[id]
        del self.meta[id]
        self._sync()
        self._update_pairs()

    def replace(self, id, pieces):
        """Replace grain ``id`` by new grains in the middle of a run (breakage).

        ``O.bodies.erase(id)`` then one ``O.bodies.append``; the contact model, the
        cached states and :attr:`particles`/:attr:`meta` follow. YADE never reuses ids:
        the new grains get fresh ids and ``O.bodies[id]`` becomes None. ``pieces`` as in
        :meth:`add_particles`, placed where they were in the grain (breakage fragments):
        they inherit the tangential histories of its nodes they keep
        (:meth:`ContactModel.replace_body <idem_yade.mechanics.contact.ContactModel.replace_body>`).
        Empty ``pieces``: the grain is only erased (comminution). Returns the new ids.
        """
        id = int(id)
        if id not in self.particles:
            raise KeyError(f"no grain with YADE id {id} in this host (grains: {sorted(self.particles)})")
        if not pieces:
            self.remove(id)
            return []
        O.forces.setPermF(id, _ZERO)
        O.forces.setPermT(id, _ZERO)
        O.bodies.erase(id)
        del self.particles[id]
        del self.meta[id]
        ids = self.add_particles(pieces, _replacing=id)
        self._check_dt_bodies()
        self._update_pairs()
        return ids

    def _update_pairs(self):
        """After a replacement or removal: the pair list updated now, from the states the next step reads
        (YADE has not moved since), so that step costs about a normal one."""
        if self._states:
            if not self._engine_motion:  # (engine motion: the host's arrays are the states)
                self._read_states()
            pos, quat, _, _ = self._views
            self.model.update_pairs(pos, quat, self._wall_pos)

    def _check_dt_bodies(self):
        """Mid-run, a fixed dt above the stable step of the new bodies is logged (once per halving)."""
        ts = self.timestep
        if ts.adaptive:
            return
        dt_c = self.model.critical_timestep()
        if ts.dt_max > ts.stable(dt_c) and dt_c < 0.5 * getattr(self, "_dt_warned", math.inf):
            self._dt_warned = dt_c
            log.warning("fixed time step dt = %.4g s is above the stable time step %.4g s of the %d bodies; "
                        "running anyway", ts.dt_max, ts.stable(dt_c), len(self.particles))

    def add_wall(self, point, normal, velocity=_ZERO, **options):
        """Add a plane wall (:func:`wall_body`) to ``O.bodies`` and the model; returns its id."""
        _, _, n = _wall_axis(normal)
        b = wall_body(point, n, velocity, **options)
        i = O.bodies.append(b)
        O.forces.reset(resetAll=False)  # see add_particles
        self.model.add_wall(i, n)
        self.walls[i] = n
        self._sync()
        return i

    @classmethod
    def from_scene(cls, scene, params=None, *, shape="levelset", label=None, allow_large_dt=False, motion="newton",
                   mirror_every=1):
        """A host holding a copy of ``scene`` (an :class:`idem_yade.mechanics.scene.Scene`).

        Bodies and walls are appended to ``O.bodies`` in increasing scene id, so into an
        empty ``O.bodies`` they keep their scene ids. ``dt``, ``dt_mode``, ``dt_safety``,
        ``damping``, ``gravity`` come from the scene; ``params`` defaults to
        ``ContactParams.from_material(scene.material)``. Each grain is coloured by its
        original grain (``meta["original"]``, else its scene id;
        :func:`idem_yade.results.palette.grain_colour`, as in the renderings). Returns
        ``(host, ids)`` with ``ids`` a dict scene id → YADE id. Fixed bodies and constant
        external forces of the scene are not carried over (ValueError).
        """
        if params is None:
            params = ContactParams.from_material(scene.material)
        host = cls(params, dt=scene.dt, damping=scene.damping, gravity=scene.gravity, label=label,
                   dt_mode=scene.dt_mode, dt_safety=scene.dt_safety, allow_large_dt=allow_large_dt, motion=motion,
                   mirror_every=mirror_every)
        ids = {}
        for sid in sorted(set(scene.bodies) | set(scene.walls)):
            if sid in scene.walls:
                w = scene.walls[sid]
                ids[sid] = host.add_wall(w.point, w.normal, w.velocity)
                continue
            b = scene.bodies[sid]
            if b.fixed or np.any(b.force != 0.0) or np.any(b.torque != 0.0):
                raise ValueError(f"scene body {sid}: fixed bodies and external forces are not carried to YADE")
            ids[sid] = host.add_particle(b.particle, b.pos, b.quat, b.vel, b.angvel, angmom=b.angular_momentum(),
                                         meta=dict(b.meta), shape=shape,
                                         color=grain_colour(int(b.meta.get("original", sid))))
        return host, ids

    def _sync(self):
        """Rebuild the cached row order, YADE state objects and wall arrays after any change."""
        if hasattr(self, "_work_arr"):  # the live work account survives the rebuild
            self._work.update(zip(self._wall_list, self._work_arr.tolist()))
        if self._engine_motion and hasattr(self, "_angmom"):
            # the grains that stay keep their angular momenta (YADE's are not written every step)
            for i, L in zip(self._id_list, self._angmom.tolist()):
                b = O.bodies[i]
                if b is not None:
                    b.state.angMom = tuple(L)
        self._ids = self.model.ids
        self._id_list = [int(i) for i in self._ids]
        self._states = [O.bodies[i].state for i in self._id_list]
        self._wall_ids_arr = self.model.wall_ids
        self._wall_list = [int(i) for i in self._wall_ids_arr]
        self._wall_states = [O.bodies[i].state for i in self._wall_list]
        nb = len(self._states)
        # the permanent forces and torques last written to YADE (NaN: none yet, so the first step writes all)
        self._f_written = _written_store(nb)
        self._t_written = _written_store(nb)
        self._inv_mass = np.array([1.0 / self.particles[i].mass for i in self._id_list], dtype=np.float64)
        self._inertia = np.array([self.particles[i].inertia for i in self._id_list], dtype=np.float64).reshape(-1, 3)
        self._buf = np.zeros(13 * nb)  # positions, orientations, velocities, angular velocities, C-contiguous views
        b = self._buf
        self._views = (b[: 3 * nb].reshape(nb, 3), b[3 * nb: 7 * nb].reshape(nb, 4), b[7 * nb: 10 * nb].reshape(nb, 3),
                       b[10 * nb:].reshape(nb, 3))
        self.refresh_walls()  # (also the list of ids read each step, grains then moving walls)
        self._result = None
        self._fast_valid = False
        if self._engine_motion:
            self._angmom = np.zeros((nb, 3))
            self._fixed = np.zeros(nb, dtype=np.bool_)
            self._mirror_buf = np.zeros((nb, 13))
            self._wall_f = np.zeros((len(self._wall_list), 3))
            self.pull_states()

    def refresh_walls(self):
        """Re-read every wall's position and velocity from YADE.

        Each step reads only the positions of the walls that move (non-zero velocity
        when last read), and their velocities are constant: call this after setting a
        wall's ``state.pos`` or ``state.vel`` yourself (or use :meth:`set_wall_velocity`).
        """
        ws = self._wall_states
        work = getattr(self, "_work_arr", None)
        if work is not None and len(work) == len(self._wall_list):  # the work so far is kept (not the last _sync's)
            self._work.update(zip(self._wall_list, work.tolist()))
        self._wall_pos = np.array([s.pos.__getinitargs__() for s in ws], dtype=np.float64).reshape(len(ws), 3)
        self._wall_vel = np.array([s.vel.__getinitargs__() for s in ws], dtype=np.float64).reshape(len(ws), 3)
        self._servos = {i: sv for i, sv in self._servos.items() if i in self.walls}
        self._servo_rows = [(self._wall_list.index(i), sv, np.asarray(self.walls[i], dtype=np.float64), ws[self._wall_list.index(i)])
                            for i, sv in self._servos.items()]
        servo_rows = {r for r, *_ in self._servo_rows}
        self._moving = [(r, s) for r, s in enumerate(ws) if np.any(self._wall_vel[r] != 0.0) or r in servo_rows]
        self._moving_rows = [r for r, _ in self._moving]
        self._wall_f_written = _written_store(len(ws))
        self._work_arr = np.array([self._work.get(i, 0.0) for i in self._wall_list], dtype=np.float64)
        # one bulk read per step: the grains, then the moving walls (13 doubles each)
        self._read_ids = self._id_list + [self._wall_list[r] for r in self._moving_rows]
        self._read_struct = struct.Struct(f"{13 * len(self._read_ids)}d")

    def set_wall_velocity(self, id, velocity):
        """Set wall ``id``'s constant velocity (m/s) in YADE and in the host's wall cache."""
        id = int(id)
        if id not in self.walls:
            raise KeyError(f"no wall with YADE id {id} in this host (walls: {sorted(self.walls)})")
        O.bodies[id].state.vel = _Vector3(*_vec3("wall velocity", velocity).tolist())
        self._servos.pop(id, None)
        self.refresh_walls()

    def set_wall_target(self, id, force, *, max_speed, gain=0.1):
        """Drive wall ``id`` by a servo towards a compressive ``force`` (N) from the next step on.

        As :meth:`idem_yade.mechanics.integrator.Engine.set_wall_target`: each step the wall's
        ``state.vel`` is set along its normal to :func:`~idem_yade.mechanics.servo.servo_speed`
        of the force it received and of its contact stiffness (at most ``max_speed`` m/s,
        closing the fraction ``gain`` of the force error per step), and
        ``NewtonIntegrator`` moves it.
        Returns the :class:`~idem_yade.mechanics.servo.WallServo`.
        """
        id = int(id)
        if id not in self.walls:
            raise KeyError(f"no wall with YADE id {id} in this host (walls: {sorted(self.walls)})")
        servo = force if isinstance(force, WallServo) else WallServo(float(force), float(max_speed), float(gain))
        self._servos[id] = servo
        self.refresh_walls()
        return servo

    def wall_work(self):
        """``{wall id: work the wall has done on the grains since the host was made, J}``
        (``Σ -f_wall · v_wall dt`` over our contact steps)."""
        return {i: float(w) for i, w in zip(self._wall_list, self._work_arr)}

    @property
    def ids(self):
        """YADE ids of the grains, in the contact model's row order."""
        return list(self._id_list)

    @property
    def wall_ids(self):
        """YADE ids of the walls, in the contact model's row order."""
        return list(self._wall_list)

    # ------------------------------------------------------------------ state
    def states(self):
        """Grains' state as arrays (rows in :attr:`ids` order).

        Returns
        -------
        pos (B, 3) m, quat (B, 4) (w, x, y, z) body → world, vel (B, 3) m/s,
        angvel (B, 3) rad/s (world)
        """
        if not self._states:
            z = np.zeros((0, 3))
            return z, np.zeros((0, 4)), z.copy(), z.copy()
        if self._engine_motion:
            return tuple(a.copy() for a in self._views)
        if _READ_STATES is not None and len(self._states) >= _FEW:
            a = np.array(_READ_STATES(self._id_list), dtype=np.float64).reshape(-1, 13)
            return a[:, 0:3].copy(), a[:, [12, 9, 10, 11]], a[:, 3:6].copy(), a[:, 6:9].copy()
        a = np.array([s.pos.__getinitargs__() + s.ori.__getinitargs__() + s.vel.__getinitargs__()
                      + s.angVel.__getinitargs__() for s in self._states])
        return a[:, 0:3], a[:, 3:7], a[:, 7:10], a[:, 10:13]

    def wall_states(self):
        """Walls' ``(point (W, 3) m, velocity (W, 3) m/s)``, rows in :attr:`wall_ids` order."""
        if not self._wall_states:
            return np.zeros((0, 3)), np.zeros((0, 3))
        a = np.array([s.pos.__getinitargs__() + s.vel.__getinitargs__() for s in self._wall_states])
        return a[:, 0:3], a[:, 3:6]

    def wall_force(self, id):
        """(3,) force the grains exert on wall ``id``, N (``O.forces.f(id)``)."""
        return np.array(O.forces.f(int(id)).__getinitargs__())

    def kinetic_energy(self):
        """Translational + rotational kinetic energy of the grains, J."""
        if self._engine_motion:
            if not self._id_list:
                return 0.0
            _, quat, vel, angvel = self._views
            return _kinetic_energy(1.0 / self._inv_mass, self._inertia, quat, vel, angvel).total
        return _states_kinetic_energy(self._states, [self.particles[i].inertia for i in self._id_list])

    # ------------------------------------------------------------------ the step
    def add_hook(self, fn, *, every=1, details=True):
        """Call ``fn(host, result)`` after every ``every``-th step (breakage checks hang here).

        As in the standalone engine (:meth:`idem_yade.mechanics.integrator.Engine.run`): after
        step ``s`` with ``(s + 1) % every == 0`` has been integrated, ``fn`` gets the
        host, with YADE's states up to date, and the :class:`ContactResult` of that step,
        which then keeps its node details (``result.node_forces(id)``,
        ``result.patches(id)``). ``fn`` may call :meth:`replace`; the new grains get
        their contact forces in the very next step. Returning ``False`` stops the run
        (:meth:`request_stop`). The call happens at the start of the next contact step
        (``O.iter`` a multiple of ``every``), or at the end of :meth:`run`.
        ``details=False``: the hook does not need the node details (cheaper steps).
        """
        every = int(every)
        if every < 1:
            raise ValueError(f"every must be >= 1 step, got {every}")
        if not callable(fn):
            raise TypeError(f"hook must be callable, got {fn!r}")
        self._hooks.append((every, fn))
        if details:
            self._detail_hooks.append(every)

    def _run_hooks(self, it):
        if it == self._hooks_ran_at or it == 0:
            return
        self._hooks_ran_at = it
        for every, fn in self._hooks:
            if it % every == 0 and fn(self, self.last) is False:
                self.request_stop()

    @property
    def last(self):
        """:class:`ContactResult` of the latest contact step (None before the first)."""
        if self._result is None and self._fast_valid:  # the kernel's buffers of the last step
            self._result = self.model.last_result()
        return self._result

    def _crossed(self, m):
        """A watched criterion (``model.watch``) met at this step: its details to :attr:`last`, stop after it."""
        if m._watch_code and m._fpar.item(F_RATIO) >= RATIO_STOP:
            if self._result is None or not self._result.has_details:
                self._result, self._fast_valid = m.last_result(details=True), False
            self.crossing, self._stop = m.watched(), True

    def step(self, details=False):
        """One contact step: [due hooks], read states, compute contacts, write permanent forces.

        Called by the ``PyRunner`` that :meth:`install` puts into ``O.engines`` (before
        ``NewtonIntegrator``), or by :meth:`run` before each ``O.step()``. ``details``:
        keep the node details in :attr:`last` (also done on steps a hook will see).

        Strategy (speed): the states of all grains and the positions of the moving walls
        (the others' are constant, as every wall's velocity between
        :meth:`refresh_walls`) come from YADE in one C++ call (:func:`_bulk_state_call`),
        as one list of floats turned into an array by ``struct`` and copied into one flat
        buffer quantity by quantity (positions of all grains, then orientations, ...), so
        each quantity is a C-contiguous view. Forces go back as tuples (:func:`_rows`) to
        ``setPermF``/``setPermT`` through ``map`` (no Python loop per body), skipping
        each grain's force, each grain's torque and each wall's force that equals the
        one YADE already holds (a grain out of contact: zero, step after step). With
        fewer than ``_FEW`` grains, plain per-body reads and loops (numpy's fixed costs
        would dominate).
        Without details, the contact kernel runs without building a ContactResult
        (:attr:`last` builds it when asked), as the standalone engine does.

        With ``motion="engine"`` the step also integrates and writes the new states into
        ``O.bodies`` (:meth:`_engine_step`); ``O.step()`` then only advances the time.
        """
        if self._engine_motion:
            self._engine_step(details, None)
            if self._mirror_pending:
                self._mirror_states()
            return
        timing = self.timing
        if timing:
            t0 = time.perf_counter()
        it = O.iter + self.iter_offset
        if self._hooks:
            self._run_hooks(it)
            details = details or any((it + 1) % every == 0 for every in self._detail_hooks)
        if timing:
            t1 = time.perf_counter()
        states = self._states
        if states:
            self._read_states()
            pos, quat, vel, angvel = self._views
            wp, wv = self._wall_pos, self._wall_vel
            if timing:
                t2 = time.perf_counter()
            m = self.model
            if details or not self._fast or m._dirty:  # (after a change, compute() repacks and checks)
                self._result = m.compute(self._ids, pos, quat, vel, angvel, wp, wv, O.dt, want_details=details)
                self._fast_valid = False
                force, torque, wall_force = self._result.force, self._result.torque, self._result.wall_force
                if self._fast:  # the kernel's buffers exist once the model has packed its bodies
                    self._fast = all(hasattr(m, a) for a in _FAST_ATTRS)
            else:
                m._run_kernel(pos, quat, vel, angvel, wp if wp.shape[0] else m._F64_0x3,
                              wv if wv.shape[0] else m._F64_0x3, O.dt, True, False)
                self._result = None
                self._fast_valid = True
                force, torque, wall_force = m._force, m._torque, m._wall_force
            self._crossed(m)
            # the step NewtonIntegrator takes next (docs/design.md §4), from this step's contacts
            dt = self._next_dt(m._fpar.item(F_DT_CRIT))
            if self._until is not None:
                dt = self._land(O.time, dt, details)
            if dt != self._dt_set:
                O.dt = dt
                self._dt_set = dt
            # the work of that step (damping, gravity, walls) and this contact step's slip work
            step_work(force, torque, vel, angvel, self._inv_mass, self.gravity, self.damping, dt, wall_force,
                      wv if wv.shape[0] else m._F64_0x3, self.work)
            self.friction += m._fpar.item(F_DISSIPATION)
            if timing:
                t3 = time.perf_counter()
            forces = O.forces
            # The rows go to YADE as tuples, one per body and quantity; they die at once and
            # make no reference cycles, so Python's cyclic collector is held off meanwhile:
            # it would run once every 700 new tuples, through every object of the process
            # (measured at 4,000 grains: 6.3 ms of writing a step with it, 2.2 ms without).
            gc_on = gc.isenabled()
            if gc_on:
                gc.disable()
            try:
                _write(forces.setPermF, self._id_list, force, self._f_written)
                _write(forces.setPermT, self._id_list, torque, self._t_written)
                if self._wall_list:
                    _write(forces.setPermF, self._wall_list, wall_force, self._wall_f_written)
            finally:
                if gc_on:
                    gc.enable()
            if self._moving:
                dt = O.dt
                fpar = m._fpar  # each wall's contact stiffness in fpar[N_FPAR:]
                for r, servo, n, st in self._servo_rows:
                    v = servo_speed(-float(wall_force[r] @ n), servo.force, float(fpar[N_FPAR + r]), dt,
                                    servo.max_speed, servo.gain) * n
                    if np.any(v != wv[r]):
                        st.vel = _Vector3(*v.tolist())
                        wv[r] = v
                # work of the walls on the grains: force at x_n times NewtonIntegrator's move to x_n+1
                self._work_arr -= dt * np.einsum("ij,ij->i", wall_force, wv)
        elif timing:
            t2 = t3 = time.perf_counter()
        if timing:
            self._count_times(t0, t1, t2, t3, time.perf_counter())

    def _read_states(self):
        """The grains' states into :attr:`_views` and the moving walls' positions into ``_wall_pos``, from YADE."""
        states = self._states
        pos, quat, vel, angvel = self._views
        wp = self._wall_pos
        nb = len(states)
        if _READ_STATES is not None and nb >= _FEW:
            a = np.frombuffer(self._read_struct.pack(*_READ_STATES(self._read_ids)), np.float64).reshape(-1, 13)
            g = a[:nb]
            pos[...] = g[:, 0:3]
            vel[...] = g[:, 3:6]
            angvel[...] = g[:, 6:9]
            quat[:, 0] = g[:, 12]  # YADE's (x, y, z, w) → (w, x, y, z)
            quat[:, 1:] = g[:, 9:12]
            if self._moving_rows:
                wp[self._moving_rows] = a[nb:, 0:3]
        else:
            self._buf[:] = np.fromiter(_chain([s.pos.__getinitargs__() for s in states]
                                              + [s.ori.__getinitargs__() for s in states]
                                              + [s.vel.__getinitargs__() for s in states]
                                              + [s.angVel.__getinitargs__() for s in states]), np.float64,
                                       self._buf.size)
            for r, s in self._moving:
                wp[r] = s.pos.__getinitargs__()

    # ------------------------------------------------------------------ engine motion
    def pull_states(self):
        """Motion ``"engine"``: read every grain's state (angular momentum included) and the walls' from YADE.

        The host moves the grains itself and only writes YADE's states; call this after
        changing a grain's ``state`` from a script in the middle of ``O.run()`` (before
        each :meth:`run` the host reads back, by itself, the grains YADE holds otherwise).
        With ``motion="newton"`` YADE's states are read every step and this does nothing.
        """
        if not self._engine_motion:
            return
        if self._states:
            self._read_states()
            self._angmom[...] = [s.angMom.__getinitargs__() for s in self._states]
        self.refresh_walls()
        self._mirror_pending = False

    def _pull_changed(self):
        """Before a run (engine motion): grains whose YADE state a script changed since the last write are read back."""
        if not self._states:
            return
        pos, quat, vel, angvel = self._views
        mine = np.concatenate((pos, vel, angvel, quat[:, 1:], quat[:, :1]), axis=1)
        if _READ_STATES is not None:
            yade_rows = np.array(_READ_STATES(self._id_list), dtype=np.float64).reshape(-1, 13)
        else:
            yade_rows = np.array([s.pos.__getinitargs__() + s.vel.__getinitargs__() + s.angVel.__getinitargs__()
                                  + s.ori.__getinitargs__() for s in self._states], dtype=np.float64)
        changed = np.flatnonzero(np.any(yade_rows != mine, axis=1))
        for r in changed.tolist():
            st = self._states[r]
            g = yade_rows[r]
            pos[r], vel[r], angvel[r] = g[0:3], g[3:6], g[6:9]
            quat[r, 0], quat[r, 1:] = g[12], g[9:12]
            self._angmom[r] = st.angMom.__getinitargs__()

    def sync_yade(self):
        """Motion ``"engine"``: write the grains' angular momenta into YADE's states (the rest is written every step).

        Done at the end of every :meth:`run` and before a change of bodies; call it
        before reading ``state.angMom`` in the middle of ``O.run()``, or saving with
        ``O.save`` then. Nothing to do with ``motion="newton"``.
        """
        if not self._engine_motion:
            return
        if self._mirror_pending:
            raise RuntimeError("sync_yade() in the middle of a step")  # pragma: no cover (not reachable from the API)
        if self._yade_behind:
            self._mirror_states()
        for st, L in zip(self._states, _rows(self._angmom)):
            st.angMom = L

    def _mirror_states(self):
        """Engine motion: the grains' states (one call), the moving walls' positions and velocities and the walls'
        forces into YADE, and ``O.dt`` = the step the states were integrated with."""
        nb = len(self._states)
        if nb:
            pos, quat, vel, angvel = self._views
            b = self._mirror_buf
            b[:, 0:3] = pos
            b[:, 3:6] = vel
            b[:, 6:9] = angvel
            b[:, 9:12] = quat[:, 1:]
            b[:, 12] = quat[:, 0]
            if _WRITE_STATES is not None and nb >= _FEW:
                _WRITE_STATES(self._id_list, b.ravel().tolist())
            else:
                for st, row in zip(self._states, b.tolist()):
                    st.pos = row[0:3]
                    st.vel = row[3:6]
                    st.angVel = row[6:9]
                    st.ori = _Quaternion(row[12], row[9], row[10], row[11])
        if self._moving:
            wp, wv = self._wall_pos, self._wall_vel
            for r, st in self._moving:
                st.pos = tuple(wp[r].tolist())
                st.vel = tuple(wv[r].tolist())
        if self._wall_list:
            _write(O.forces.setPermF, self._wall_list, self._wall_f, self._wall_f_written)
        if O.dt != self._dt_set:
            O.dt = self._dt_set
        if self._bounds is not None and O.iter % _BOUNDS_EVERY == 0:
            self._bounds()
        self._mirror_pending = False
        self._yade_behind = False

    def _mirror_step(self, force=False):
        """Engine motion, in :meth:`run`: the pending states into YADE (if the iteration they are of is a multiple of
        :attr:`mirror_every`, or ``force``), then ``O.step()`` (YADE's iteration and time)."""
        k = self.mirror_every
        if force or k == 1 or (O.iter + 1 + self.iter_offset) % k == 0:
            self._mirror_states()
        else:
            if O.dt != self._dt_set:
                O.dt = self._dt_set
            self._mirror_pending = False
            self._yade_behind = True
        O.step()

    def _engine_step(self, details, pipe):
        """Engine motion: [due hooks], the contact step of the host's states, then their integration (a step ahead
        of YADE until :meth:`_mirror_states`).

        ``pipe`` (:class:`_KernelThread`, in :meth:`run`): the contact kernel runs on it while
        this thread writes the previous step's states into YADE and calls ``O.step()``;
        None: those happen first (a step with details, a hook, the first step, ``O.run()``).
        The order of the standalone engine's step (:meth:`idem_yade.mechanics.integrator.Engine.step`):
        contacts, the step from the critical one, integration, then the walls (servo,
        work, motion).
        """
        timing = self.timing
        if timing:
            t0 = time.perf_counter()
        it = O.iter + self.iter_offset + (1 if self._mirror_pending else 0)
        if self._hooks:
            if (self._mirror_pending and it != self._hooks_ran_at and it != 0
                    and any(it % every == 0 for every, _ in self._hooks)):
                self._mirror_step(force=True)  # the hooks see YADE at this step
            self._run_hooks(it)
            details = details or any((it + 1) % every == 0 for every in self._detail_hooks)
        if timing:
            t1 = time.perf_counter()
        m = self.model
        pos, quat, vel, angvel = self._views
        wp, wv = self._wall_pos, self._wall_vel
        wpk = wp if wp.shape[0] else m._F64_0x3
        wvk = wv if wv.shape[0] else m._F64_0x3
        dt_in = self._dt_set  # the step that brought the bodies here (the springs' increment)
        if self._states:
            fast = not details and self._fast and not m._dirty
            if not (fast and pipe is not None) and self._mirror_pending:
                self._mirror_step()
            if timing:
                t2 = time.perf_counter()
            if not fast:
                self._result = m.compute(self._ids, pos, quat, vel, angvel, wp, wv, dt_in, want_details=details)
                self._fast_valid = False
                force, torque, wall_force = self._result.force, self._result.torque, self._result.wall_force
                if self._fast:
                    self._fast = all(hasattr(m, a) for a in _FAST_ATTRS)
            else:
                m._run_kernel(pos, quat, vel, angvel, wpk, wvk, dt_in, True, False,
                              launch=pipe.launcher(self._mirror_step) if self._mirror_pending else None)
                self._result = None
                self._fast_valid = True
                force, torque, wall_force = m._force, m._torque, m._wall_force
            self._crossed(m)
            dt = self._next_dt(m._fpar.item(F_DT_CRIT))
            if self._until is not None:  # (the states are a step ahead of O.time while a mirror is pending)
                dt = self._land(O.time + (dt_in if self._mirror_pending else 0.0), dt, details)
            self.friction += m._fpar.item(F_DISSIPATION)
            _integrate_kernel(pos, quat, vel, angvel, self._angmom, self._inv_mass, self._inertia, self._fixed,
                              force, torque, self.gravity, self.damping, dt, wall_force if wp.shape[0] else wpk,
                              wvk, self.work)
            if timing:
                t3 = time.perf_counter()
        else:
            if self._mirror_pending:
                self._mirror_step()
            dt = self._dt_set
            wall_force = np.zeros_like(wp)
            if timing:
                t2 = t3 = time.perf_counter()
        if self._moving:
            fpar = m._fpar  # each wall's contact stiffness in fpar[N_FPAR:]
            for r, servo, n, st in self._servo_rows:
                wv[r] = servo_speed(-float(wall_force[r] @ n), servo.force, float(fpar[N_FPAR + r]), dt,
                                    servo.max_speed, servo.gain) * n
            # work of the walls on the grains: force at x_n times the move to x_n+1
            self._work_arr -= dt * np.einsum("ij,ij->i", wall_force, wv)
            wp += wv * dt
        if wp.shape[0]:
            self._wall_f[...] = wall_force
        self._dt_set = dt
        self._mirror_pending = True
        if timing:
            self._count_times(t0, t1, t2, t3, time.perf_counter())

    def _land(self, now, dt, details):
        """The step from ``now`` (s, O.time's clock) towards :attr:`_until`: shortened to land on it (sets
        :attr:`_landed`); without the contact details asked for, half the way, to land on the next step."""
        dt, landed = land_on(now, dt, self._until)
        if landed and self._want_details and not details:
            dt, landed = 0.5 * (self._until - now), False
        self._landed = landed
        return dt

    def _count_times(self, t0, t1, t2, t3, t4):
        """Add one step's parts to :meth:`timings`: hooks t0–t1, read t1–t2, contact t2–t3, write t3–t4."""
        c = self._t
        c[0] += 1
        c[1] += t2 - t1
        c[2] += t3 - t2
        c[3] += t4 - t3
        c[4] += t1 - t0

    def timings(self):
        """:class:`HostTimings` of the steps since :meth:`reset_timings`, while :attr:`timing` was on."""
        return HostTimings(*self._t)

    def reset_timings(self):
        self._t = [0, 0.0, 0.0, 0.0, 0.0, 0.0]

    # ------------------------------------------------------------------ engines and runs
    def install(self, extra_engines=(), *, collider=None):
        """Set ``O.dt`` and ``O.engines``; returns the engine list.

        A fixed ``dt`` above the stable step of the grains (``dt_safety`` × the bound
        :meth:`ContactModel.critical_timestep
        <idem_yade.mechanics.contact.ContactModel.critical_timestep>`) is refused here
        (ValueError with both numbers), before the first step, unless ``allow_large_dt``.

        ``O.engines`` = ForceResetter, [InsertionSortCollider], our PyRunner (``iterPeriod=1,
        initRun=True``, label :attr:`label`: :meth:`step` through a name in ``__main__``),
        NewtonIntegrator (damping, gravity, label ``label + "Newton"``; not with
        ``motion="engine"``: the host moves the bodies), then ``extra_engines``. The bodies
        get bounds (the 3D view, YADE's tools) from the collider (``collider=True``, the
        default with ``"newton"``; ``mask = 0``: no interaction; Verlet distance 5 % of the
        smallest bounding radius: seldom runs, docs/yade.md), or with ``"engine"`` (no
        collider: it needs NewtonIntegrator) from a BoundDispatcher called every 10 iterations.
        """
        if collider is None:
            collider = not self._engine_motion
        elif collider and self._engine_motion:
            raise ValueError("collider=True needs motion='newton': YADE's collider looks for NewtonIntegrator "
                             "in O.engines, which motion='engine' leaves out")
        setattr(__main__, self.label, self.step)
        self._engine = _yw.PyRunner(iterPeriod=1, initRun=True, command=f"{self.label}()", label=self.label)
        self._newton = _yw.NewtonIntegrator(damping=self.damping, gravity=_Vector3(*self.gravity.tolist()),
                                            label=self.label + "Newton")
        engines = [_yw.ForceResetter()]
        if collider:
            radii = [p.bounding_radius for p in self.particles.values()]
            skin = 0.05 * min(radii) if radii else 1e-6
            engines.append(_yw.InsertionSortCollider([_yw.Bo1_LevelSet_Aabb(), _yw.Bo1_Wall_Aabb()],
                                                     verletDist=skin, label=self.label + "Collider"))
        elif self._engine_motion and _BOUNDS:  # no collider (it needs NewtonIntegrator): bounds all the same
            self._bounds = _yw.BoundDispatcher([_yw.Bo1_LevelSet_Aabb(), _yw.Bo1_Wall_Aabb()])
        dt_c = self.model.critical_timestep()
        self.timestep.check_start(dt_c, what=f"the {len(self.particles)} grains", allow=self.allow_large_dt)
        O.dt = self.timestep.dt
        self._dt_set = O.dt
        if self._engine_motion:
            self._newton = None
            self.pull_states()
        O.engines = engines + [self._engine] + ([] if self._newton is None else [self._newton]) + list(extra_engines)
        if self._bounds is not None:
            self._bounds()
        return O.engines

    def request_stop(self):
        """Stop after the current step: ends :meth:`run` and pauses ``O.run()``."""
        self._stop = True
        O.pause()

    def run(self, n_steps, *, want_details=False, until=None):
        """Run ``n_steps`` steps (or until :meth:`request_stop`) from a Python loop; returns steps done.

        ``until`` (s, ``O.time``'s clock): stop earlier, at the step that reaches this time,
        shortened to land on it (:func:`idem_yade.mechanics.timestep.land_on`; no step if
        it is reached already).

        Each iteration calls :meth:`step` then ``O.step()`` with our ``PyRunner`` off;
        the other engines (``NewtonIntegrator``, progress and check ``PyRunner``s) run
        inside ``O.step()`` as usual. The trajectory is the one ``O.run(n_steps)`` gives,
        bit for bit, with about 15 µs less per step (docs/yade.md). ``want_details``:
        the last step's :attr:`last` keeps its node details; a watched criterion stops it (:meth:`_crossed`).
        """
        if self._engine is None:
            raise RuntimeError("call install() before run()")
        n_steps = int(n_steps)
        self.crossing = None
        if until is not None:
            until = float(until)
            if reached(O.time + (self._dt_set if self._engine_motion and self._mirror_pending else 0.0), until):
                return 0
        self._until, self._landed, self._want_details = until, False, bool(want_details)
        if self._engine_motion:
            try:
                return self._run_engine(n_steps, want_details)
            finally:
                self._until, self._landed = None, False
        self._stop = False
        self._engine.dead = True
        step, o_step, ts = self.step, O.step, self.timestep
        done = 0
        t_start = time.perf_counter()
        try:
            last = n_steps - 1
            while done < n_steps and not self._stop:
                step(want_details and (done == last or (until is not None and may_land(O.time, until, ts.dt))))
                o_step()
                done += 1
                if self._landed:
                    break
        finally:
            self._engine.dead = False
            self._until, self._landed = None, False
        if self._hooks and not self._stop:
            self._run_hooks(O.iter + self.iter_offset)
        if self.timing:
            self._t[5] += time.perf_counter() - t_start
        return done

    def _run_engine(self, n_steps, want_details):
        """:meth:`run` with ``motion="engine"``: each step's contact kernel runs on a second thread while this one
        writes the previous step's states into YADE and calls ``O.step()``; the last states are written at the end,
        with the angular momenta. The same trajectory as :meth:`step` from ``O.run()``, bit for bit."""
        self._stop = False
        self._engine.dead = True
        self._pull_changed()
        pipe = (_KernelThread() if n_steps > 1 and len(self._states) >= self.pipeline_min_grains and self._fast
                else None)
        done = 0
        t_start = time.perf_counter()
        until = self._until
        ts = self.timestep
        try:
            last = n_steps - 1
            step = self._engine_step
            while done < n_steps and not self._stop:
                # (the states are a step ahead of O.time while a mirror is pending)
                d = want_details and (done == last or (until is not None and may_land(
                    O.time + (self._dt_set if self._mirror_pending else 0.0), until, ts.dt)))
                step(d, pipe)
                done += 1
                if self._landed:
                    break
            if self._mirror_pending:
                self._mirror_step(force=True)
        finally:
            self._engine.dead = False
            if pipe is not None:
                pipe.close()
        self.sync_yade()
        if self._hooks and not self._stop:
            self._run_hooks(O.iter + self.iter_offset)
        if self.timing:
            self._t[5] += time.perf_counter() - t_start
        return done
