"""BLAS on one thread: the same results on any number of CPUs (issue 29).

OpenBLAS splits some of its work between threads, one per CPU by default, and the
split changes the last bits of a result: ``np.linalg.eigh`` / ``eigvalsh`` of a 3×3
matrix (its tridiagonal reduction, ``dsytrd``, has no small-size cut-off) differ between
1 and 2 threads in about half the cases, and a long ``X.T @ w`` sums in a different
order. A grain's principal frame (``particles.particle``), its principal stresses (the
breakage criterion) and so the whole trajectory would follow the CPU count.

So BLAS runs on one thread: :func:`pin` is called once when :mod:`idem_yade` is imported
(numpy's BLAS is loaded by then), which covers the particles built before a run (set-ups,
packing, ``ImageParticle.from_mask``), and :func:`one_thread` holds it around every run
(:meth:`idem_yade.runner.Simulation.run`), in case other code raised it meanwhile.
Nothing here is slower on one thread: every product is (N, 3) × (3, 3) or 3 × 3.

``IDEM_YADE_BLAS_THREADS=keep`` in the environment leaves BLAS as the environment sets it
(``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``); results then depend on that count.
"""

from __future__ import annotations

import contextlib
import logging
import os

import numpy  # noqa: F401  (loads numpy's BLAS, so that the controller finds it)

log = logging.getLogger(__name__)

#: environment variable; ``keep`` leaves BLAS's thread count alone
ENV = "IDEM_YADE_BLAS_THREADS"

_controller = None


def enabled():
    """Whether idem_yade pins BLAS to one thread (not when ``IDEM_YADE_BLAS_THREADS=keep``)."""
    return os.environ.get(ENV, "").strip().lower() != "keep"


def _get_controller():
    # created once: its scan of the loaded libraries takes milliseconds, entering and
    # leaving a limit with it about 11 µs (threadpoolctl.threadpool_limits() scans each time)
    global _controller
    if _controller is None:
        import threadpoolctl

        _controller = threadpoolctl.ThreadpoolController()
    return _controller


def blas_threads():
    """The thread counts of the BLAS libraries loaded in this process (a list, one per library)."""
    return [lib.num_threads for lib in _get_controller().select(user_api="blas").lib_controllers]


def pin():
    """Set every loaded BLAS library to one thread for the rest of the process (unless disabled)."""
    if not enabled():
        log.info("%s=keep: BLAS keeps %s threads; results depend on that count", ENV, blas_threads())
        return
    _get_controller().limit(limits=1, user_api="blas")


@contextlib.contextmanager
def one_thread():
    """BLAS on one thread inside the block, its former count restored after (unless disabled)."""
    if not enabled():
        yield
        return
    with _get_controller().limit(limits=1, user_api="blas"):
        yield
