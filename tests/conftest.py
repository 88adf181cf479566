"""Test-wide set-up: numba may run two threads even on a one-CPU machine (issue 29).

numba's thread pool is as large as ``NUMBA_NUM_THREADS`` when it starts, which defaults
to the CPUs this process may use; on one CPU (``taskset -c 0``, a one-CPU container)
``numba.set_num_threads(2)`` would then be refused, and the tests that compare one and two
threads could not run. So the pool is made at least two threads large, and the tests run
on the CPU count as before (``numba.set_num_threads``) unless a test asks for more. The
variable is set only while numba starts: subprocesses get the environment as it was.
"""

import os

_set = "NUMBA_NUM_THREADS" not in os.environ
if _set:
    os.environ["NUMBA_NUM_THREADS"] = str(max(2, len(os.sched_getaffinity(0))))

import numba  # noqa: E402

numba.set_num_threads(min(numba.config.NUMBA_NUM_THREADS, numba.config.NUMBA_DEFAULT_NUM_THREADS))
if _set:
    del os.environ["NUMBA_NUM_THREADS"]
