"""Say once, on stderr and in the log, when numba compiles one of idem_yade's kernels (no cache for it yet).

Contract: :func:`install` registers a numba event listener (``numba:compile`` fires only
when a kernel is compiled, not when it is loaded from the on-disk cache in
``__pycache__``); the first compilation of a kernel of this package prints one line.
``python3 -m idem_yade warm-up`` (:mod:`idem_yade.runner.warmup`, run by
``tools/setup.sh``) fills the cache, so that a user's first run does not compile.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["install", "MESSAGE"]

log = logging.getLogger("idem_yade")

#: The line said at the first compilation.
MESSAGE = ("compiling the numba kernels (once, about a minute; `python3 -m idem_yade warm-up` does it "
           "ahead of time)…")

_state = {"installed": False, "said": False}


def _ours(event):
    disp = (getattr(event, "data", None) or {}).get("dispatcher")
    module = getattr(getattr(disp, "py_func", None), "__module__", "") or ""
    return module.startswith("idem_yade")


def install():
    """Register the listener (once; nothing without numba's event API)."""
    if _state["installed"]:
        return
    _state["installed"] = True
    try:
        from numba.core import event
    except ImportError:  # pragma: no cover (numba without its event API)
        return

    class _Notice(event.Listener):
        def on_start(self, ev):
            if not _state["said"] and _ours(ev):
                _state["said"] = True
                log.info(MESSAGE)
                sys.stderr.write(f"[idem_yade] {MESSAGE}\n")
                sys.stderr.flush()

        def on_end(self, ev):
            pass

    event.register("numba:compile", _Notice())
