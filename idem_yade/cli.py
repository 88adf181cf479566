"""The ``idem-yade`` command: ``run`` an experiment, ``sweep`` orientations, ``plot`` outputs, ``demo`` the method.

Contract: a thin argparse front end; each subcommand calls one library function, prints
progress for people and returns a process exit code (0 success, 1 a failure of the
command, 2 a usage error).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main", "build_parser"]


# ---------------------------------------------------------------------------
# plot
# ---------------------------------------------------------------------------

def _cmd_plot(args):
    from .results import plots

    for out in args.out_dirs:
        paths = plots.plot_all(out)
        print(f"{out}: wrote {len(paths)} figures to {Path(out) / 'plots'}")
        for p in paths:
            print(f"  {p.name}")
    if args.orientation_study is not None:
        png = plots.plot_orientation_study(args.out_dirs, args.orientation_study)
        print(f"orientation study over {len(args.out_dirs)} runs: {png}")
    return 0


# ---------------------------------------------------------------------------
# run and sweep
# ---------------------------------------------------------------------------

_SCRIPTS = {"three-particle": "three_particle.py", "single-sphere": "single_sphere.py", "oedometer": "oedometer.py"}


def _params(pairs):
    return {name: value for name, value in pairs}


def _default_out(scene):
    return Path("out") / scene.replace("-", "_")


def _cmd_run(args):
    from .experiments.setups import setup_from_dict
    from .results.plots import plot_all
    from .simulation import run_standalone, run_yade

    out = args.out if args.out is not None else _default_out(args.scene)
    setup = setup_from_dict(args.scene, _params(args.param))
    if args.engine == "yade":
        return run_yade(setup, out, overwrite=args.overwrite, n_steps=args.steps)
    if setup.name == "oedometer":
        print(f"idem-yade run oedometer (standalone engine): {setup.n_grains} grains ({setup.source}), porosity "
              f"{setup.porosity:g}, {setup.loading} control, σ_B = {setup.strength / 1e6:g} MPa → {out}", flush=True)
    else:
        print(f"idem-yade run {args.scene} (standalone engine): {setup.n_steps:,} steps of {setup.dt:g} s, "
              f"top wall to {setup.target_displacement * 1e3:g} mm, σ_B = {setup.strength / 1e6:g} MPa → {out}",
              flush=True)
    sim = run_standalone(setup, out, overwrite=args.overwrite, n_steps=args.steps)
    if setup.name == "oedometer":
        if sim.packing is not None:
            print(f"packing: {sim.packing.summary()}")
        sim = sim.sim
    paths = plot_all(out)
    t = sim.timings
    print(f"done: {len(sim.events)} breakages; contact+integration {t['contact']:.1f} s, breakage {t['breakage']:.1f} s, "
          f"output {t['output']:.1f} s; {len(paths)} figures in {Path(out) / 'plots'}")
    return 0


def _cmd_demo(args):
    from .results.fracture_demo import demo_figure

    png = demo_figure(args.out, size=args.size, seed=args.seed)
    print(f"fracture demo: {png}")
    return 0


def _cmd_sweep(args):
    from .ensemble import orientation_study

    out = args.out if args.out is not None else Path("out") / "orientation_study"
    png = orientation_study(
        args.scene, out, seeds=args.orientation_seeds, params=_params(args.param), n_steps=args.steps,
        workers=args.workers, scheduler=args.scheduler, overwrite=args.overwrite,
    )
    print(f"orientation study over {len(args.orientation_seeds)} runs: {png}")
    return 0


# ---------------------------------------------------------------------------
# parser
# ---------------------------------------------------------------------------

def build_parser():
    """The argparse parser of ``idem-yade``."""
    parser = argparse.ArgumentParser(
        prog="idem-yade",
        description="Graph-based 3D breakage of image-based particles (Amir Hosseini & Tahmasebi) for YADE.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("plot", help="write the PNG figures of one or more runs to OUT_DIR/plots/",
                       description="Write the figures of a run (Figs. 11, 15-19, 21) to OUT_DIR/plots/*.png.")
    p.add_argument("out_dirs", nargs="+", type=Path, metavar="OUT_DIR", help="output directory of a run")
    p.add_argument("--orientation-study", type=Path, metavar="PNG", default=None,
                   help="also plot the shape distributions over all given runs (Figs. 22-23) to PNG")
    p.set_defaults(func=_cmd_plot)

    r = sub.add_parser("run", help="run an experiment (the paper's, or an oedometer) and plot it",
                       description="Run the three-particle compression, the single-sphere crushing or the "
                                   "oedometric compression of a crushable pack (standalone engine, or YADE with "
                                   "--engine yade), then write the figures.")
    r.add_argument("scene", choices=tuple(_SCRIPTS))
    r.add_argument("--out", type=Path, default=None, metavar="DIR", help="output directory (default out/<scene>)")
    r.add_argument("--engine", choices=("standalone", "yade"), default="standalone")
    r.add_argument("--param", nargs=2, action="append", default=[], metavar=("NAME", "VALUE"),
                   help="override a parameter, e.g. --param strength 45e6 --param grain_voxels 32")
    r.add_argument("--steps", type=int, default=None, help="stop after this many steps (a short run)")
    r.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier run in DIR")
    r.set_defaults(func=_cmd_run)

    w = sub.add_parser("sweep", help="the orientation study (Figs. 22-23): one run per initial orientation",
                       description="Run the experiment once per orientation seed (in parallel on Dask), "
                                   "then plot the shape-descriptor distributions.")
    w.add_argument("scene", choices=("three-particle",))
    w.add_argument("--orientation-seeds", type=int, nargs="+", default=[0, 1, 2, 3], metavar="SEED")
    w.add_argument("--out", type=Path, default=None, metavar="DIR")
    w.add_argument("--param", nargs=2, action="append", default=[], metavar=("NAME", "VALUE"))
    w.add_argument("--steps", type=int, default=None)
    w.add_argument("--workers", type=int, default=2, help="local Dask workers (0: run one after another here)")
    w.add_argument("--scheduler", default=None, help="address of a running Dask scheduler (instead of a local cluster)")
    w.add_argument("--overwrite", action="store_true")
    w.set_defaults(func=_cmd_sweep)

    d = sub.add_parser("demo", help="draw the fracture method on one grain (stress, path, sheets, fragments)",
                       description="Break one angular grain under three loads and draw the steps of the method "
                                   "on sections: the Boussinesq stress (log scale), the Dijkstra path, the sheet "
                                   "and the fragments.")
    d.add_argument("out", type=Path, metavar="PNG")
    d.add_argument("--size", type=int, default=48, help="voxels across the grain")
    d.add_argument("--seed", type=int, default=3, help="seed of the grain's shape")
    d.set_defaults(func=_cmd_demo)
    return parser


def main(argv=None):
    """Entry point of ``idem-yade`` and ``python3 -m idem_yade``; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except NotImplementedError as exc:
        print(f"idem-yade {args.command}: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"idem-yade {args.command}: error: {exc}", file=sys.stderr)
        return 1
