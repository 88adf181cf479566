"""Breakage: a loaded particle in, its fragments out (paper §2.2, Eqs. 10–16).

Contract: :func:`break_particle` takes one :class:`~idem_yade.particles.ImageParticle`,
its world placement (position m, rotation body → world, velocities) and the contact
patches that load it (points m and forces N, world frame). It checks the stress
criterion and, if the grain fails, returns a :class:`BreakResult`: the fracture sheets
and the fragments as new particles on the parent's voxel size, each with its world
placement, velocity, Weibull-scaled strength (Pa) and mass (kg). The fragments' voxels
add up to the parent's exactly, with the fines: a failing grain that cannot be cut into
two pieces above the minimum fragment (a fraction of its original grain's volume, or a
length, with a voxel floor) is comminuted — no fragment, all of it fines — and chips
below the minimum are fines. The fines stay in the mechanics as unbreakable sphere bodies
of their exact mass (:mod:`~idem_yade.breakage.fines`; ``BreakageConfig(fines="vanish")``
lets them leave instead). With ``BreakageConfig(cascade=True)`` (the engines'
setting) the fragments that fail at once under their share of the parent's contacts
break in the same call. Nothing here moves a body or touches a host.

Modules, in the order of the method:

- :mod:`~idem_yade.breakage.stress` — particle stress, Tresca, von Mises, the criterion,
  the Weibull size effect (Eqs. 10–12, 16).
- :mod:`~idem_yade.breakage.fracture` — coupling, the Boussinesq field (Eq. 13), the
  inverted cost, Dijkstra, the fracture sheet (Eq. 14).
- :mod:`~idem_yade.breakage.fragment` — side codes, set operations (Eq. 15),
  26-connected labelling, the minimum fragment and the fines, new particles.
- :mod:`~idem_yade.breakage.fines` — the fines' chips and their unbreakable fine bodies.
- :mod:`~idem_yade.breakage.breaker` — :func:`break_particle`, the front door.

``idem-yade demo out.png`` draws the method on one grain
(:mod:`idem_yade.results.fracture_demo`).
"""

from .breaker import STAGES, BreakageConfig, BreakResult, CriterionCheck, break_particle, check_criterion
from .fragment import Fragment
from .stress import StressState, stress_state

__all__ = [
    "break_particle",
    "check_criterion",
    "BreakageConfig",
    "BreakResult",
    "CriterionCheck",
    "Fragment",
    "StressState",
    "stress_state",
    "STAGES",
]
