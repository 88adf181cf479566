"""Wall control: a plane wall driven at a set velocity or by a servo towards a target force.

Contract: :class:`WallServo` is the plain-data description of a servo-controlled wall
(target force in N, largest speed in m/s, force band in N); :func:`servo_speed` turns
the force the grains put on the wall into the wall's speed along its normal for the
next step. Both hosts (the standalone :class:`~idem_yade.mechanics.integrator.Engine`
and :class:`idem_yade.hosts.yade_host.YadeHost`) call it once per step, so a stress
stage runs the same in either. Units are SI; speeds are positive *into* the grains
(along the wall's normal).

The law (a proportional servo with a saturated speed, as the stress controllers of DEM
codes, e.g. YADE's ``TriaxialStressController``, limit the wall's motion per step)::

    v = max_speed * clip((F_target - F) / band, -1, 1)

with ``F = -f_wall · n`` the compressive force the grains exert on the wall (``f_wall``
the force the wall receives, ``n`` its unit normal towards the grains). Far from the
target the wall moves at ``max_speed`` (a constant loading rate, so the inertial number
of a stress stage is bounded as in a strain stage); within ``band`` of it, it slows in
proportion to the error, so it settles on the target instead of overshooting.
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
    band : float
        Force error at which the wall moves at ``max_speed``, N (``> 0``); default, when
        built with :meth:`make`, 5 % of ``force`` (or of ``floor`` if larger).
    """

    force: float
    max_speed: float
    band: float

    def __post_init__(self):
        for name, allow_zero in (("force", True), ("max_speed", False), ("band", False)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0.0 or (
                    v == 0.0 and not allow_zero):
                raise ValueError(f"WallServo.{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {v!r}")

    @classmethod
    def make(cls, force, *, max_speed, band=None, floor=0.0):
        """A servo with ``band`` defaulting to 5 % of ``max(force, floor)`` (N).

        Raises ValueError when both ``force`` and ``floor`` are 0 and no ``band`` is given
        (the band would be zero).
        """
        force = float(force)
        if band is None:
            band = 0.05 * max(force, float(floor))
            if not band > 0.0:
                raise ValueError(f"a servo to force {force!r} N needs band > 0 N (or floor > 0 N)")
        return cls(force, float(max_speed), float(band))

    def speed(self, compressive_force):
        """Speed along the normal (m/s, > 0 into the grains) for the measured force (N)."""
        return servo_speed(compressive_force, self.force, self.max_speed, self.band)


def servo_speed(compressive_force, target, max_speed, band):
    """The servo law of the module docstring.

    Parameters
    ----------
    compressive_force : float
        Force the grains put on the wall now, N (``-f_wall · n``).
    target : float
        Target force, N.
    max_speed : float
        m/s.
    band : float
        N.

    Returns
    -------
    float
        Wall speed along its normal for the next step, m/s; positive into the grains.
    """
    e = (target - compressive_force) / band
    if e > 1.0:
        e = 1.0
    elif e < -1.0:
        e = -1.0
    return max_speed * e
