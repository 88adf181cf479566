"""Mechanics: bodies in a scene, node-to-surface contacts and Newton–Euler motion (paper §2.1.2–2.1.3).

Contract: a :class:`Scene` holds image particles placed in the **world frame** (centroid
position m, orientation quaternion body → world, velocities m/s and rad/s) and planar
walls. :class:`ContactModel` takes the bodies' states and returns, per body and per
wall, the force (N) and torque about the centroid (N m) of every penetrating surface
node (normal spring, tangential spring with Coulomb friction), and the contact patches
that breakage reads. :class:`Engine` is the standalone integrator: the same step as
YADE's ``NewtonIntegrator`` with its local damping. Units are SI.

Modules:

- :mod:`~idem_yade.mechanics.scene` — the scene description (bodies, walls, material).
- :mod:`~idem_yade.mechanics.contact` — broad phase, narrow phase, the contact law (per
  unit area of surface by default), the critical time step of the contacts.
- :mod:`~idem_yade.mechanics.timestep` — the time-step rule both hosts follow.
- :mod:`~idem_yade.mechanics.integrator` — the standalone Newton–Euler engine.
- :mod:`~idem_yade.mechanics.servo` — a wall servo-controlled to a target force.
"""

from .contact import ContactModel, ContactParams, ContactPatches, ContactResult, coordination_number, critical_timestep
from .integrator import Engine
from .scene import Body, Material, Scene, Wall
from .servo import WallServo
from .timestep import TimeStep

__all__ = [
    "Scene",
    "Body",
    "Wall",
    "Material",
    "ContactParams",
    "ContactModel",
    "ContactResult",
    "ContactPatches",
    "critical_timestep",
    "coordination_number",
    "TimeStep",
    "Engine",
    "WallServo",
]
