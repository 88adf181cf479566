"""Cost of the bounds (``Body.bound``) that ``motion="engine"`` gives YADE's bodies: alternating A/B runs, their ratio.

Run it in YADE (each run is a fresh ``yade`` process, alternately with and without the
``BoundDispatcher``):

    /usr/bin/python3 benchmarks/bench_engine_bounds.py [ROUNDS] [STEPS]

It prints each run's steps/s (the scripts' own "done:" line) and the ratio of the
means, with / without.
"""

import os
import re
import subprocess
import sys
import tempfile

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))

_CHILD = """
import sys
sys.path.insert(0, {root!r})
import idem_yade.hosts._yade_loop as L
L._BOUNDS = {bounds}
from idem_yade.runner.yade_script import main
main("three_particle", ["grain_voxels=16", "max_steps={steps}", "motion=engine", "shape=levelset", "out=",
                        "progress_seconds=1000"])
from yade import O
b = O.bodies[0].bound
print("BOUND", None if b is None else (tuple(b.min), tuple(b.max)))
"""


def one(bounds, steps):
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as fh:
        fh.write(_CHILD.format(root=ROOT, bounds=bounds, steps=steps))
    try:
        out = subprocess.run(["yade", "-n", "-x", fh.name], capture_output=True, text=True, timeout=900).stdout
    finally:
        os.unlink(fh.name)
    rate = float(re.search(r"\(([\d,]+) steps/s\)", out).group(1).replace(",", ""))
    bound = re.search(r"BOUND (.*)", out).group(1)
    return rate, bound


def main(rounds=2, steps=3000):
    rates = {True: [], False: []}
    for _ in range(rounds):
        for bounds in (True, False):
            rate, bound = one(bounds, steps)
            rates[bounds].append(rate)
            print(f"bounds={bounds!s:<5} {rate:8,.0f} steps/s  body 0 bound: {bound}", flush=True)
    mean = {k: sum(v) / len(v) for k, v in rates.items()}
    print(f"with / without bounds: {mean[True] / mean[False]:.3f} (steps/s ratio over {rounds} alternating rounds)")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
