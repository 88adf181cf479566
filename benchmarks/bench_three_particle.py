"""Wall time of the full three-particle run at default settings, both engines (issue: breakage end to end).

Run: /usr/bin/python3 benchmarks/bench_three_particle.py [--engines standalone yade] [--param NAME VALUE ...]

Each engine runs the paper's three-particle compression (ThreeParticleSetup defaults:
Table 1, 48 voxels per grain, top wall to 0.4 mm at 2 m/s, breakage on) into a fresh
temporary folder, once, and the table gives the wall time split into contact +
integration, breakage and output, with the number of breakages and grains at the end.
Target: under 3 minutes for each engine on this 2-core machine.
"""

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def run_standalone(params, out):
    from idem_yade.results.analysis import load_timeseries
    from idem_yade.experiments.setups import setup_from_dict
    from idem_yade.runner import run_standalone as run

    setup = setup_from_dict("three-particle", params)
    t0 = time.perf_counter()
    sim = run(setup, out, progress=False)
    wall = time.perf_counter() - t0
    ts = load_timeseries(out)
    return dict(wall=wall, **sim.timings, breakages=len(sim.events), grains=int(ts["grain_count"][-1]),
                peak=float(ts["top_force"].max()))


def run_yade(params, out):
    from idem_yade.results.analysis import load_timeseries

    args = [f"{k}={v}" for k, v in params.items()] + [f"out={out}", "progress_seconds=60"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("DISPLAY", None)
    t0 = time.perf_counter()
    proc = subprocess.run(["yade", "-n", "-x", os.path.join(ROOT, "yade_scripts", "three_particle.py"), *args],
                          capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"yade failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    m = re.search(r"contact\+integration ([\d.]+) s, breakage ([\d.]+) s, output ([\d.]+) s", proc.stdout)
    split = dict(contact=float(m.group(1)), breakage=float(m.group(2)), output=float(m.group(3))) if m else {}
    n = re.search(r"(\d+) breakages", proc.stdout)
    ts = load_timeseries(out)
    return dict(wall=wall, **split, breakages=int(n.group(1)) if n else -1, grains=int(ts["grain_count"][-1]),
                peak=float(ts["top_force"].max()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--engines", nargs="+", default=["standalone", "yade"], choices=["standalone", "yade"])
    ap.add_argument("--param", nargs=2, action="append", default=[], metavar=("NAME", "VALUE"))
    ap.add_argument("--keep", default=None, help="keep the outputs under this folder")
    args = ap.parse_args(argv)
    params = dict(args.param)
    base = args.keep or tempfile.mkdtemp(prefix="bench3p_")
    rows = []
    for engine in args.engines:
        out = os.path.join(base, engine)
        shutil.rmtree(out, ignore_errors=True)
        print(f"running {engine} ...", flush=True)
        r = (run_standalone if engine == "standalone" else run_yade)(params, out)
        rows.append((engine, r))
    print(f"\nthree-particle run, defaults{' + ' + str(params) if params else ''} (200,000 steps of 1 ns)")
    print(f"{'engine':<12}{'wall s':>9}{'contact s':>11}{'breakage s':>12}{'output s':>10}{'breaks':>8}{'grains':>8}{'peak N':>9}")
    for engine, r in rows:
        print(f"{engine:<12}{r['wall']:>9.1f}{r.get('contact', float('nan')):>11.1f}{r.get('breakage', float('nan')):>12.1f}"
              f"{r.get('output', float('nan')):>10.1f}{r['breakages']:>8d}{r['grains']:>8d}{r['peak']:>9.1f}")
    print("target: under 180 s per engine")
    from idem_yade.results.analysis import breakage_summary

    for engine, _ in rows:
        s = breakage_summary(os.path.join(base, engine))
        print(f"\n{engine}: grains {s.grain_count[0]} -> {s.grain_count[1]}; originals broken {list(s.originals_broken)} "
              f"of {list(s.originals)}; first peak {s.first_peak:.1f} N; "
              f"top-wall force drops after every breakage: {s.force_drops_after_each_breakage}")
        for e in s.events:
            print(f"  step {e.step:>7,}  grain {e.parent:>3}  {e.mechanism:<14} top force {e.force_before:6.1f} N -> {e.force_after:6.1f} N")
    if args.keep is None:
        shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
