"""The same results on one CPU and on all of them (issue 29).

OpenBLAS splits its work between as many threads as there are CPUs, and a 3×3 ``eigh``
(a grain's principal frame, its principal stresses) changes in the last bits with the
split; idem_yade therefore runs BLAS on one thread (:mod:`idem_yade._blas`). These tests
run a short three-particle run in subprocesses: on one CPU (``taskset``: one BLAS and one
numba thread) and on all CPUs with two BLAS threads set before idem_yade is imported and
two numba threads (so that the comparison means the same on a one-CPU machine), and
compare every dataset of the two ``timeseries.h5`` bit for bit (``tools/compare_runs.py``).
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import idem_yade
from idem_yade import _blas

ROOT = Path(__file__).resolve().parents[1]
#: 1,000 steps of the three-particle run: the grains touch the walls and each other
#: from the start, and the first difference (the grains' principal frames) is at step 0
STEPS = 1000
#: BLAS raised to two threads before idem_yade is imported, then the CLI
TWO_THREADS = ("import sys, numpy, threadpoolctl; threadpoolctl.threadpool_limits(2, 'blas'); "
               "from idem_yade.cli import main; sys.exit(main(sys.argv[1:]))")


def _compare():
    spec = importlib.util.spec_from_file_location("compare_runs", ROOT / "tools" / "compare_runs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.compare


def _run(out, *, one_cpu, env=None):
    args = ["run", "three-particle", "--steps", str(STEPS), "--out", str(out), "--param", "output_every", "250"]
    e = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                           "NUMBA_NUM_THREADS", _blas.ENV)}
    e.update(env or {})
    if one_cpu:
        cmd = ["taskset", "-c", str(min(os.sched_getaffinity(0))), sys.executable, "-m", "idem_yade", *args]
    else:
        e["NUMBA_NUM_THREADS"] = "2"
        cmd = [sys.executable, "-c", TWO_THREADS, *args]
    proc = subprocess.run(cmd, cwd=ROOT, env=e, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return out


@pytest.mark.skipif(shutil.which("taskset") is None, reason="needs taskset (util-linux) to run on one CPU")
def test_a_run_on_one_cpu_is_bit_for_bit_the_run_on_all_cpus_with_two_threads(tmp_path):
    a = _run(tmp_path / "one_cpu", one_cpu=True)
    b = _run(tmp_path / "all_cpus", one_cpu=False)
    diffs, n = _compare()(a, b)
    assert n > 50 and not diffs, diffs


def test_importing_idem_yade_sets_blas_to_one_thread_and_a_run_holds_it():
    assert _blas.enabled() and _blas.blas_threads() and set(_blas.blas_threads()) == {1}
    import threadpoolctl

    with threadpoolctl.threadpool_limits(2, user_api="blas"):
        assert set(_blas.blas_threads()) == {2}
        with _blas.one_thread():  # what Simulation.run holds around the step loop
            assert set(_blas.blas_threads()) == {1}
        assert set(_blas.blas_threads()) == {2}  # and gives back after
    assert idem_yade.__version__


def test_blas_is_left_alone_when_asked():
    code = ("import numpy, threadpoolctl; threadpoolctl.threadpool_limits(2, 'blas'); "
            "import idem_yade; from idem_yade import _blas; print(_blas.blas_threads())")
    for value, expect in (("keep", "[2]"), ("", "[1]")):
        env = dict(os.environ, **{_blas.ENV: value})
        out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0, out.stderr[-2000:]
        assert out.stdout.strip().splitlines()[-1] == expect, (value, out.stdout)
