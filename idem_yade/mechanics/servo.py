"""Wall control: a plane wall driven at a set velocity or by a servo towards a target force.

Contract: :class:`WallServo` is the plain-data description of a servo-controlled wall
(target force in N, largest speed in m/s, gain); :func:`servo_speed` turns the force the
grains put on the wall and the wall's contact stiffness into the wall's speed along its
normal for the next step. Both hosts (the standalone
:class:`~idem_yade.mechanics.integrator.Engine` and
:class:`idem_yade.hosts.yade_host.YadeHost`) call it once per step, so a stress stage runs
the same in either. Units are SI; speeds are positive *into* the grains (along the wall's
normal).

The law is the servo of PFC (Itasca, *PFC3D manual*, "servo-mechanism": the wall speed
``G (σ_required − σ_measured)`` with ``G = α A / (k_n N_c Δt)``), with a saturated speed::

    v = clip(gain * (F_target - F) / (k_wall * dt), -max_speed, +max_speed)

``F = -f_wall · n`` is the compressive force the grains exert on the wall (``f_wall`` the
force the wall receives, ``n`` its unit normal towards the grains), ``k_wall`` the wall's
contact stiffness now (the sum of its node springs' stiffnesses,
:meth:`~idem_yade.mechanics.contact.ContactModel.wall_stiffness`), ``dt`` the time
step. Each step closes the fraction ``gain`` of the force error as a quasi-static Newton
step on the wall's position would; ``gain < 1`` keeps it stable while the grains respond.
Without contact (``k_wall = 0``) the wall moves at ``max_speed`` towards the target, so the
loading rate, and the inertial number, of a stress stage is bounded as in a strain stage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["WallServo", "servo_speed"]


@dataclass(frozen=True)
class WallServo:
    """A servo-controlled wall (see the module docstring).

    Attributes
    ----------
    force : float
        Target compressive force on the wall, N (``>= 0``).
    max_speed : float
        Largest speed of the wall along its normal, m/s (``> 0``).
    gain : float
        Fraction of the force error closed per step, in (0, 1] (0.1 by default).
    """

    force: float
    max_speed: float
    gain: float = 0.1

    def __post_init__(self):
        for name, allow_zero in (("force", True), ("max_speed", False), ("gain", False)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0.0 or (
                    v == 0.0 and not allow_zero):
                raise ValueError(f"WallServo.{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {v!r}")
        if self.gain > 1.0:
            raise ValueError(f"WallServo.gain must be in (0, 1], got {self.gain!r}")

    def speed(self, compressive_force, stiffness, dt):
        """Speed along the normal (m/s, > 0 into the grains) for the measured force (N),
        the wall's contact stiffness (N/m) and the time step (s)."""
        return servo_speed(compressive_force, self.force, stiffness, dt, self.max_speed, self.gain)


def servo_speed(compressive_force, target, stiffness, dt, max_speed, gain):
    """The servo law of the module docstring.

    Parameters
    ----------
    compressive_force : float
        Force the grains put on the wall now, N (``-f_wall · n``).
    target : float
        Target force, N.
    stiffness : float
        Contact stiffness of the wall now, N/m (0 without contact).
    dt : float
        Time step, s.
    max_speed : float
        m/s.
    gain : float
        In (0, 1].

    Returns
    -------
    float
        Wall speed along its normal for the next step, m/s; positive into the grains.
    """
    err = target - compressive_force
    if stiffness > 0.0:
        v = gain * err / (stiffness * dt)
    else:
        v = max_speed if err > 0.0 else (-max_speed if err < 0.0 else 0.0)
    if v > max_speed:
        return max_speed
    if v < -max_speed:
        return -max_speed
    return v
