"""Compare two runs' ``timeseries.h5`` dataset by dataset: bit for bit, or within a tolerance.

    /usr/bin/python3 tools/compare_runs.py OUT_A OUT_B [--rtol 1e-9]

Prints each dataset that differs (or is missing on one side) and exits 1 if any does;
attributes that record the run itself (wall-clock times, paths) are not compared.
"""

import argparse
import sys
from pathlib import Path

import h5py
import numpy as np


def datasets(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out


def compare(a, b, rtol=0.0):
    """List of ``(name, reason)`` for the datasets of two timeseries.h5 files that differ."""
    da, db = datasets(Path(a) / "timeseries.h5" if Path(a).is_dir() else a), datasets(Path(b) / "timeseries.h5" if Path(b).is_dir() else b)
    diffs = []
    for name in sorted(set(da) | set(db)):
        if name not in da or name not in db:
            diffs.append((name, "only in " + ("B" if name not in da else "A")))
            continue
        x, y = np.asarray(da[name]), np.asarray(db[name])
        if x.shape != y.shape or x.dtype != y.dtype:
            diffs.append((name, f"shape/dtype {x.shape} {x.dtype} vs {y.shape} {y.dtype}"))
        elif x.dtype.kind in "fc":
            same = np.array_equal(x, y, equal_nan=True) if rtol == 0 else np.allclose(x, y, rtol=rtol, atol=0, equal_nan=True)
            if not same:
                err = np.nanmax(np.abs(x - y) / np.maximum(np.abs(y), 1e-300))
                diffs.append((name, f"max relative difference {err:.3g}"))
        elif x.dtype.kind == "O":  # variable-length rows (events' fragments, masses)
            if len(x) != len(y) or not all(np.array_equal(np.asarray(u), np.asarray(v)) for u, v in zip(x.ravel(), y.ravel())):
                diffs.append((name, "variable-length rows differ"))
        elif x.dtype.kind == "V" or x.dtype.names:
            if x.tobytes() != y.tobytes():
                diffs.append((name, "records differ"))
        elif not np.array_equal(x, y):
            diffs.append((name, "values differ"))
    return diffs, len(set(da) | set(db))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--rtol", type=float, default=0.0, help="relative tolerance for floats (0: bit for bit)")
    args = ap.parse_args(argv)
    diffs, n = compare(args.a, args.b, args.rtol)
    for name, why in diffs:
        print(f"{name}: {why}")
    print(f"{n - len(diffs)} of {n} datasets identical" + ("" if args.rtol == 0 else f" within rtol {args.rtol:g}"))
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
