"""The standalone host: :class:`Host` over the Newton–Euler engine of :mod:`idem_yade.mechanics.integrator`.

Contract: :class:`StandaloneHost` wraps an :class:`~idem_yade.mechanics.integrator.Engine`
and its :class:`~idem_yade.mechanics.scene.Scene` (world frame, SI) in the host protocol
of :mod:`idem_yade.hosts.base`, so :class:`idem_yade.runner.loop.Simulation` drives it
exactly as it drives YADE.
"""

from __future__ import annotations

import math

import numpy as np

from ..mechanics.integrator import Engine
from ..mechanics.scene import Scene
from ..results.analysis import kinetic_energy
from .base import BodyView, Crossing, HostBase, initial_of

__all__ = ["StandaloneHost"]


class StandaloneHost(HostBase):
    """:class:`Host` over :class:`idem_yade.mechanics.integrator.Engine` and its :class:`~idem_yade.mechanics.scene.Scene`."""

    def __init__(self, scene, *, top_wall=None, bottom_wall=None, **engine_kwargs):
        self.scene = scene
        self.engine = Engine(scene, **engine_kwargs)
        top, bottom = scene.loading_walls()  # the scene's named walls, else the legacy order
        self.top_wall = top if top_wall is None else int(top_wall)
        self.bottom_wall = bottom if bottom_wall is None else int(bottom_wall)
        self._initial = initial_of(self.bodies())
        self.crossing = None

    # ------------------------------------------------------------------ checkpoints
    def get_state(self):
        """The host's whole state for a checkpoint (:mod:`idem_yade.results.checkpoint`): scene, engine, model.

        Bodies (particle, pose, velocities, angular momentum, meta) and walls in the
        scene's order, the scene's time, step, time step (``dt``, the upper bound or fixed
        step, with its mode and safety fraction), damping, gravity, material and id
        counter, the engine's live arrays, its time-step rule (the step in force) and the
        contact model's state (:meth:`~idem_yade.mechanics.integrator.Engine.get_state`).
        """
        eng = self.engine
        engine_state = eng.get_state()  # packs bodies added since the last step first
        eng.sync()
        return {"kind": "standalone", **self.scene.get_state(), "top_wall": self.top_wall,
                "bottom_wall": self.bottom_wall, "initial": dict(self._initial), "params": eng.params,
                "engine": engine_state}

    @classmethod
    def from_state(cls, state):
        """The host of :meth:`get_state`'s state, continuing bit for bit (no start-up checks: they ran at the start)."""
        if state.get("kind") != "standalone":
            raise ValueError(f"this checkpoint's host is {state.get('kind')!r}, not the standalone engine")
        scene = Scene.from_state(state)
        # the run's start-up checks (overlaps, dt) are not repeated mid-run; the state sets allow_large_dt back
        host = cls(scene, top_wall=state["top_wall"], bottom_wall=state["bottom_wall"], params=state["params"],
                   allow_large_dt=True, allow_overlap=True, overlap_tolerance=math.inf)
        host.engine.set_state(state["engine"])
        host._initial = dict(state["initial"])
        return host

    @property
    def step(self):
        return self.scene.step

    @property
    def time(self):
        return self.scene.time

    @property
    def dt(self):
        """The step in force, s."""
        return self.engine.dt

    def dt_range(self):
        """``(smallest, largest)`` step since the last call, s."""
        return self.engine.dt_range()

    @property
    def dt_max(self):
        """The user's step, s: the upper bound of the adaptive step, or the fixed one."""
        return self.engine.timestep.dt_max

    def advance(self, n, *, want_details, until=None, strengths=None, criterion="both"):
        """Run ``n`` steps (fewer at ``until`` or when a watched criterion is met: :attr:`crossing`); returns the steps done."""
        done = self.engine.step(int(n), want_details=want_details, until=until, strengths=strengths,
                                criterion=criterion)
        c = self.engine.crossing
        self.crossing = None if c is None else Crossing(self.step, self.time, c[1], c[0])
        return done

    def contacts(self):
        return self.engine.last_contacts

    def bodies(self):
        e = self.engine
        if self.scene.version != e._version:  # bodies changed since the engine's last pack: the scene's own states
            e.sync()
            return [
                BodyView(b.id, b.particle, b.pos.copy(), b.quat.copy(), b.vel.copy(), b.angvel.copy(), b.meta)
                for b in self.scene.bodies.values()
            ]
        # Strategy: the views' states are rows of one copy of each of the engine's live
        # arrays (a copy per body and quantity was most of a breakage check's cost)
        # (rows as ``list(array)``: numpy makes the row views in one call)
        ids = e.ids.tolist()
        bodies = self.scene.bodies
        rows = [list(a.copy()) for a in (e.pos, e.quat, e.vel, e.angvel)]
        if ids != list(bodies):  # the engine's rows in another order than the scene's bodies
            row = dict(zip(ids, range(len(ids))))
            rows = [[r[row[i]] for i in bodies] for r in rows]
            ids = list(bodies)
        return [BodyView(i, b.particle, p, q, v, w, b.meta)
                for i, b, p, q, v, w in zip(ids, map(bodies.__getitem__, ids), *rows)]

    def particles(self):
        return {b.id: b.particle for b in self.scene.bodies.values()}

    def kinetic_energy(self):
        """Kinetic energy of the grains, J: from the engine's arrays, no body views (the scene's
        states when bodies changed since the engine's last pack)."""
        e = self.engine
        if self.scene.version != e._version or e.ids.size == 0:
            return super().kinetic_energy()
        return kinetic_energy(1.0 / e.inv_mass, e.inertia, e.quat, e.vel, e.angvel).total

    @property
    def model(self):
        """The engine's :class:`~idem_yade.mechanics.contact.ContactModel`."""
        return self.engine.model

    def _work(self):
        return self.engine.work.copy()

    def _friction(self):
        return self.engine.friction

    def replace(self, parent_id, fragments):
        self.engine.sync()
        new = self.scene.replace_body(parent_id, fragments)
        # the fragments' set-up (geometry, pairs) now, at the breakage, not in the next step
        self.engine.sync_from_scene()
        return [b.id for b in new]

    def set_wall_velocity(self, id, velocity):
        """Move wall ``id`` at ``velocity`` (3-vector, m/s) from the next step on."""
        self.engine.set_wall_velocity(id, velocity)

    def set_wall_target(self, id, force, *, max_speed, gain=0.1):
        """Servo wall ``id`` towards a compressive ``force`` (N); see :meth:`Engine.set_wall_target`."""
        return self.engine.set_wall_target(id, force, max_speed=max_speed, gain=gain)

    def wall_work(self):
        """``{wall id: work done on the grains since the start, J}``."""
        return {int(i): float(w) for i, w in zip(self.engine.wall_ids, self.engine.wall_work)}

    def wall_state(self):
        eng = self.engine
        if self.scene.version == eng._version:
            # the engine's live walls (the scene's are written back only by a sync)
            for s, i in enumerate(eng.wall_ids.tolist()):
                self.scene.walls[i].point = eng.wall_pos[s].copy()
        walls = [self.scene.walls[i] for i in sorted(self.scene.walls)]
        res = self.engine.last_contacts
        force = np.zeros((len(walls), 3))
        if res is not None:
            index = {int(w): k for k, w in enumerate(res.wall_ids)}
            for k, w in enumerate(walls):
                if w.id in index:
                    force[k] = res.wall_force[index[w.id]]
        point = np.array([w.point for w in walls]).reshape(-1, 3)
        velocity = np.array([w.velocity for w in walls]).reshape(-1, 3)
        e = self.engine
        if e._version == self.scene.version:  # the engine's live walls (the scene's are synced now and then)
            rows = {int(w): k for k, w in enumerate(e.wall_ids)}
            for k, w in enumerate(walls):
                if w.id in rows:
                    point[k] = e.wall_pos[rows[w.id]]
                    velocity[k] = e.wall_vel[rows[w.id]]
        return [w.id for w in walls], point, np.array([w.normal for w in walls]).reshape(-1, 3), velocity, force
