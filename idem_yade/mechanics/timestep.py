"""The time-step rule of both hosts: never above a safety fraction of the critical step of the bodies in contact (docs/design.md §4).

Contract: a :class:`TimeStep` holds the rule — a mode, the step ``dt`` the user gave, a
safety fraction — and turns the critical step that each contact computation reports
(:attr:`ContactResult.dt_critical <idem_yade.mechanics.contact.ContactResult.dt_critical>`,
``min_b sqrt(m_b* / k_b)`` over the bodies in contact, s) into the step to integrate
with. The standalone engine (:class:`~idem_yade.mechanics.integrator.Engine`) and the
YADE host (:class:`~idem_yade.hosts.yade_host.YadeHost`, which sets ``O.dt``) use it
alike. Units: s.

- ``"adaptive"`` (default): ``dt_n = min(dt, safety × dt_c,n)``. The paper's 1e-9 s is
  the upper bound; the step is lowered when a small fragment or a deep contact needs it
  and raised again when it no longer does.
- ``"fixed"``: ``dt_n = dt`` always. A fixed ``dt`` above the stable one — ``safety``
  times the bound :meth:`ContactModel.critical_timestep
  <idem_yade.mechanics.contact.ContactModel.critical_timestep>` (every node of a body in
  contact at once) — is refused before the run starts, with both numbers. Later
  (fragments appear, contacts deepen), a step above the stable one is logged, once per
  halving, and the run goes on.

The step is chosen from the contacts present at its start: a body that comes into contact
during a step taken at the upper bound penetrates by up to its approach speed × ``dt``
before the rule sees the contact, and that first overlap stores energy no force paid for.
Keep the upper bound so that this is small against the overlaps of interest (the paper's
1 ns at 2 m/s: 2 nm, against µm overlaps).

Why a safety fraction: ``dt_c = sqrt(m*/k_b)`` is 1/ω of a body on its springs (``m*``
takes its turning into account), and the leapfrog scheme is stable below 2/ω. Bodies
sharing springs raise ω: two equal bodies on one spring by √2, the alternating mode of a
chain of equal bodies by 2 with twice the springs per body; in both the limit is
1.41 ``dt_c``, and a lighter body between heavier ones has its own, smaller ``dt_c``. The
default 0.7 keeps the step under half of that limit (measured: a fragment squeezed
between plates stays stable up to 1.0, tests/test_standalone.py).
"""

from __future__ import annotations

import logging
import math

__all__ = ["TimeStep", "DT_MODES", "DEFAULT_SAFETY", "LANDING_RTOL", "land_on", "reached", "may_land", "next_on_grid"]

log = logging.getLogger(__name__)

#: The time-step modes.
DT_MODES = ("adaptive", "fixed")

#: Default safety fraction of the critical step.
DEFAULT_SAFETY = 0.7

#: Relative tolerance on a target time (a check, an output, the end): a step that lands
#: within ``LANDING_RTOL × target`` of it lands on it. It covers the rounding of the time
#: summed step by step (measured: 4.5e-12 of the time after 450,000 steps of 1 ns), so a
#: fixed step whose count reaches the target takes no extra, tiny step.
LANDING_RTOL = 1.0e-10


def reached(time, target):
    """Whether ``time`` (s) is at or past ``target`` (s), within :data:`LANDING_RTOL`."""
    return time >= target - LANDING_RTOL * abs(target)


def may_land(time, target, dt):
    """Whether a step of up to 1.5 ``dt`` (s) from ``time`` may land on ``target`` (s): a host
    keeps the contact details of such a step (the step is chosen after its contacts)."""
    return target is not None and target - time <= 1.5 * dt + LANDING_RTOL * abs(target)


def next_on_grid(time, interval):
    """The first multiple of ``interval`` after ``time`` (s), one that ``time`` has landed on not counted:
    the next check or row of a cadence in simulated time."""
    k = math.floor(time / interval) + 1
    while reached(time, k * interval):
        k += 1
    return k * interval


def land_on(time, dt, target):
    """The step to take from ``time`` towards ``target`` and whether it lands there, ``(dt, landed)``.

    Intervals are in simulated time (DESIGN.md §4): the step that would pass ``target`` is
    shortened to end on it, and one that ends within :data:`LANDING_RTOL` of it is taken
    unchanged (a fixed step that reaches the target in a whole number of steps stays bit
    for bit the same). ``target=None``: ``(dt, False)``. Units: s.
    """
    if target is None:
        return dt, False
    left = target - time
    tol = LANDING_RTOL * abs(target)
    if left > dt + tol:
        return dt, False
    if abs(left - dt) <= tol:
        return dt, True
    return max(left, 0.0), True


class TimeStep:
    """The step in force, from the user's ``dt``, a mode and a safety fraction.

    Parameters
    ----------
    dt : float
        s: the upper bound (``"adaptive"``) or the step (``"fixed"``).
    mode : {"adaptive", "fixed"}
    safety : float
        In (0, 1]: the fraction of the critical step never exceeded.

    Attributes
    ----------
    dt : float
        The step in force, s (the last one returned by :meth:`next`).
    dt_max : float
        The user's ``dt``, s.
    """

    __slots__ = ("dt", "dt_max", "mode", "safety", "_warned", "_low", "_high")

    def __init__(self, dt, *, mode="adaptive", safety=DEFAULT_SAFETY):
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a finite positive time in s, got {dt!r}")
        if mode not in DT_MODES:
            raise ValueError(f"dt_mode must be one of {DT_MODES}, got {mode!r}")
        safety = float(safety)
        if not (math.isfinite(safety) and 0.0 < safety <= 1.0):
            raise ValueError(f"dt_safety must be in (0, 1], got {safety!r}")
        self.dt_max = dt
        self.dt = dt
        self.mode = mode
        self.safety = safety
        self._warned = math.inf
        self._low = dt
        self._high = dt

    @property
    def adaptive(self):
        return self.mode == "adaptive"

    def stable(self, dt_critical):
        """The stable step ``safety × dt_critical``, s."""
        return self.safety * float(dt_critical)

    def check_start(self, dt_bound, *, what="the bodies", allow=False):
        """Before a run: refuse a fixed ``dt`` above ``safety × dt_bound`` (ValueError with both numbers).

        ``dt_bound`` is the critical-step bound of the bodies (every node in contact),
        s. With ``allow`` the run is only warned about. In adaptive mode nothing is
        refused (the step is lowered when the contacts need it); a bound below the
        upper ``dt`` is logged at INFO.
        """
        stable = self.stable(dt_bound)
        if self.dt_max <= stable:
            return
        msg = (f"time step dt = {self.dt_max:.4g} s is above the stable time step {stable:.4g} s "
               f"({self.safety:g} × the critical time step {dt_bound:.4g} s of {what} with every node in contact)")
        if self.adaptive:
            log.info("%s; the adaptive step will stay below %g × the critical step of the contacts", msg,
                     self.safety)
        elif allow:
            log.warning("%s; running anyway (allow_large_dt)", msg)
        else:
            raise ValueError(msg + "; lower dt, use dt_mode='adaptive', or pass allow_large_dt=True")

    def next(self, dt_critical):
        """The step to integrate with, s, after a contact step that reported ``dt_critical`` (s).

        Adaptive: ``min(dt_max, safety × dt_critical)``; fixed: ``dt_max`` (logged once
        per halving when it is above the stable step).
        """
        if self.adaptive:
            dt = self.dt_max
            s = self.safety * dt_critical
            if s < dt:
                dt = s
        else:
            dt = self.dt_max
            if dt > self.safety * dt_critical:
                self._warn_fixed(dt_critical)
        self.dt = dt
        if dt < self._low:
            self._low = dt
        if dt > self._high:
            self._high = dt
        return dt

    def _warn_fixed(self, dt_critical):
        stable = self.safety * dt_critical
        if stable < 0.5 * self._warned:
            self._warned = stable
            log.warning("fixed time step dt = %.4g s is above the stable time step %.4g s of the contacts "
                        "(%.3g × their critical step %.4g s); running anyway", self.dt_max, stable, self.safety,
                        dt_critical)

    def note(self, dt):
        """Record a step ``dt`` (s) taken outside :meth:`next` (a host's fast loop) in the range."""
        if dt < self._low:
            self._low = dt
        if dt > self._high:
            self._high = dt
        self.dt = dt

    def take_range(self):
        """``(smallest, largest)`` step since the last call, s; starts the next range at the step in force."""
        out = (self._low, self._high)
        self._low = self._high = self.dt
        return out
