"""The standalone host: :class:`Host` over the Newton–Euler engine of :mod:`idem_yade.mechanics.integrator`.

Contract: :class:`StandaloneHost` wraps an :class:`~idem_yade.mechanics.integrator.Engine`
and its :class:`~idem_yade.mechanics.scene.Scene` (world frame, SI) in the host protocol
of :mod:`idem_yade.hosts.base`, so :class:`idem_yade.simulation.Simulation` drives it
exactly as it drives YADE.
"""

from __future__ import annotations

import numpy as np

from ..mechanics.integrator import Engine
from .base import BodyView, HostBase, initial_of

__all__ = ["StandaloneHost"]


class StandaloneHost(HostBase):
    """:class:`Host` over :class:`idem_yade.mechanics.integrator.Engine` and its :class:`~idem_yade.mechanics.scene.Scene`."""

    def __init__(self, scene, *, top_wall=None, bottom_wall=None, **engine_kwargs):
        self.scene = scene
        self.engine = Engine(scene, **engine_kwargs)
        walls = sorted(scene.walls)
        self.top_wall = walls[1] if top_wall is None and len(walls) > 1 else top_wall
        self.bottom_wall = walls[0] if bottom_wall is None and walls else bottom_wall
        self._initial = initial_of(self.bodies())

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

    def advance(self, n, *, want_details):
        self.engine.step(int(n), want_details=want_details)

    def contacts(self):
        return self.engine.last_contacts

    def bodies(self):
        self.engine.sync()
        return [
            BodyView(b.id, b.particle, b.pos.copy(), b.quat.copy(), b.vel.copy(), b.angvel.copy(), b.meta)
            for b in self.scene.bodies.values()
        ]

    def particles(self):
        return {b.id: b.particle for b in self.scene.bodies.values()}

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
        return [b.id for b in new]

    def wall_state(self):
        walls = [self.scene.walls[i] for i in sorted(self.scene.walls)]
        res = self.engine.last_contacts
        force = np.zeros((len(walls), 3))
        if res is not None:
            index = {int(w): k for k, w in enumerate(res.wall_ids)}
            for k, w in enumerate(walls):
                if w.id in index:
                    force[k] = res.wall_force[index[w.id]]
        return (
            [w.id for w in walls],
            np.array([w.point for w in walls]).reshape(-1, 3),
            np.array([w.normal for w in walls]).reshape(-1, 3),
            np.array([w.velocity for w in walls]).reshape(-1, 3),
            force,
        )
