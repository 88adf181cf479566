"""Hosts: the engines that Algorithm 1 runs over — standalone, or YADE.

Contract: a host moves the bodies and computes their contacts; it implements the small
:class:`~idem_yade.hosts.base.Host` protocol (advance n steps, the bodies' states and
particles, the walls, the contacts of the last step, replace a broken body by its
fragments, a snapshot), in the world frame and SI units, so that
:class:`idem_yade.runner.loop.Simulation` drives both the same way. Both hosts call the
same contact code (:mod:`idem_yade.mechanics.contact`).

- :mod:`~idem_yade.hosts.base` — the protocol, the body view, the snapshot.
- :mod:`~idem_yade.hosts.standalone` — over :class:`idem_yade.mechanics.Engine`.
- :mod:`~idem_yade.hosts.yade_host` — over YADE's ``O`` (importable only inside the
  ``yade`` executable, so it is not imported here).
"""

from .base import BodyView, Host, HostBase, initial_of, make_snapshot
from .standalone import StandaloneHost

__all__ = ["Host", "HostBase", "BodyView", "StandaloneHost", "make_snapshot", "initial_of"]
