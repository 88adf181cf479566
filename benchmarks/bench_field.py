"""Node-query throughput of the trilinear value + gradient kernel (docs/design.md §3).

Run: /usr/bin/python3 benchmarks/bench_field.py [--grain-voxels 64] [--queries 2000000]

Queries are the kind contacts make: points near the surface of a grain (its surface
nodes displaced by up to a voxel), in the field's grid frame. Prints a table in million
queries per second for the numba kernel (one core) and the plain-numpy reference.
"""

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numba  # noqa: E402

from idem_yade.particles import field  # noqa: E402
from idem_yade.particles.particle import ImageParticle  # noqa: E402


def _best_of(fn, repeat):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grain-voxels", type=int, default=64, help="sphere diameter in voxels")
    ap.add_argument("--queries", type=int, default=2_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    numba.set_num_threads(1)

    d = args.grain_voxels
    n = d + 4
    c = (n - 1) / 2
    x = np.arange(n) - c
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    h = 0.75e-3 / d
    p = ImageParticle.from_mask(X**2 + Y**2 + Z**2 <= (d / 2) ** 2, h, density=2650.0)
    rng = np.random.default_rng(0)
    base = p.body_to_grid(p.nodes)
    pick = rng.integers(0, base.shape[0], args.queries)
    # surface-ordered queries (as a contact loop over nodes makes them), jittered by a voxel
    pick.sort()
    q = base[pick] + rng.uniform(-h, h, size=(args.queries, 3))
    f = np.ascontiguousarray(p.field)
    vals = np.empty(args.queries)
    grads = np.empty((args.queries, 3))
    kernel = field._trilinear_kernel
    kernel(f, p.field_origin, 1.0 / h, q[:10], vals[:10], grads[:10])  # compile
    t_nb = _best_of(lambda: kernel(f, p.field_origin, 1.0 / h, q, vals, grads), args.repeat)
    t_wrap = _best_of(lambda: field.trilinear(f, p.field_origin, h, q), args.repeat)
    m = min(args.queries, 200_000)
    t_np = _best_of(lambda: field.trilinear_numpy(f, p.field_origin, h, q[:m]), max(1, args.repeat // 2)) * args.queries / m
    f32 = f.astype(np.float32)
    kernel(f32, p.field_origin, 1.0 / h, q[:10], vals[:10], grads[:10])
    t_32 = _best_of(lambda: kernel(f32, p.field_origin, 1.0 / h, q, vals, grads), args.repeat)

    print(f"field grid {f.shape} ({f.nbytes / 2**20:.1f} MiB float64), {args.queries:,} queries, 1 thread")
    print(f"{'kernel':<34}{'M queries/s':>12}{'ns/query':>10}")
    for name, t in [
        ("numba kernel (float64 field)", t_nb),
        ("numba kernel (float32 field)", t_32),
        ("field.trilinear (checks + alloc)", t_wrap),
        ("numpy reference", t_np),
    ]:
        print(f"{name:<34}{args.queries / t / 1e6:>12.1f}{t / args.queries * 1e9:>10.1f}")
    print("target: >= 40 M queries/s for the numba kernel on one core")


if __name__ == "__main__":
    main()
