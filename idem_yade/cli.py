"""The ``idem-yade`` command: ``run`` an experiment, ``resume`` it, ``sweep`` orientations, ``plot`` outputs, ``demo`` the method.

Contract: a thin argparse front end; each subcommand calls one library function, prints
progress for people and returns a process exit code (0 success, 1 a failure of the
command, 2 a usage error, 130/143 a run stopped by SIGINT/SIGTERM after its checkpoint).

Every value is given the same way, negative numbers in e-notation included
(``--param strength -1e6`` or ``--param strength=-1e6``), and reaches the library's
checks, whose messages name the parameter and its value; advice they give in Python
terms (``allow_large_dt=True``) is followed by its command-line form.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

__all__ = ["main", "build_parser", "parameter_help"]


class _Parser(argparse.ArgumentParser):
    """argparse that takes any number (``-1e6``, ``-inf``, ``-.5``) as a value, never as an option."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(
            r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


def _steps(text):
    """``--steps``: a whole number of steps >= 0 (0 runs none)."""
    from .experiments.setups import convert_param
    from .runner.loop import check_steps

    try:
        return check_steps(convert_param("--steps", text, 0), "--steps")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _count(name, minimum):
    def parse(text):
        from .experiments.setups import _check_int, convert_param

        try:
            return _check_int(name, convert_param(name, text, 0), minimum)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return parse


def _seconds(text, flag="--checkpoint-seconds"):
    from .experiments.setups import convert_param

    try:
        v = convert_param(flag, text, None, kind="float")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if v is not None and not (v > 0.0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"{flag} must be a finite time > 0 s (or none), got {text!r}")
    return v


#: Advice in library messages → its command-line form.
_HINTS = (
    ("allow_large_dt=True", "--allow-large-dt"),
    ("allow_overlap=True", "--allow-overlap"),
    ("overwrite=True", "--overwrite"),
    ("keep_partial=True", "--keep-partial"),
    ("allow_fast_wall=True", "--allow-fast-wall"),
)


def _with_hints(text):
    extra = [cli for py, cli in _HINTS if py in text]
    return text + (f" (on the command line: {', '.join(extra)})" if extra else "")


def _split_params(argv):
    """``--param NAME=VALUE`` → ``--param NAME VALUE`` (both forms work)."""
    out = []
    k = 0
    while k < len(argv):
        a = argv[k]
        if a == "--param" and k + 1 < len(argv) and "=" in argv[k + 1]:
            name, _, value = argv[k + 1].partition("=")
            out += [a, name, value]
            k += 2
            continue
        if a.startswith("--param="):
            name, _, value = a[len("--param="):].partition("=")
            out += ["--param", name, value]
            k += 1
            continue
        out.append(a)
        k += 1
    return out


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

_SCRIPTS = {"three-particle": "three_particle.py", "single-sphere": "single_sphere.py", "plates": "plates.py",
            "oedometer": "oedometer.py"}


class _RunHelp(argparse.Action):
    """``run [EXPERIMENT] --help``: the options, then every parameter of EXPERIMENT with its default, unit and meaning.

    The parameters come from the set-up dataclass's field comments
    (:func:`idem_yade.experiments.params.parameter_table`), the one source of their docs.
    """

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        parser.print_help()
        scene = getattr(namespace, "scene", None)
        print()
        if scene is None:
            print(f"The parameters of an experiment, with their defaults and units: idem-yade run EXPERIMENT --help "
                  f"(EXPERIMENT one of {', '.join(_SCRIPTS)}).")
        else:
            print(parameter_help(scene))
        parser.exit()


def parameter_help(scene):
    """The text of ``idem-yade run SCENE --help``'s parameter list (``--param NAME VALUE``)."""
    from .experiments.params import parameter_table
    from .experiments.setups import _SETUPS

    cls = _SETUPS[scene]
    lines = [f"parameters of {scene} ({cls.__name__}), given as --param NAME VALUE; SI units, '—' dimensionless:"]
    return "\n".join(lines + parameter_table(cls))


def _params(pairs):
    return {name: value for name, value in pairs}


def _default_out(scene):
    return Path("out") / scene.replace("-", "_")


def _run_options(args):
    return dict(overwrite=args.overwrite, keep_partial=args.keep_partial, allow_large_dt=args.allow_large_dt,
                checkpoint_every=args.checkpoint_every, checkpoint_seconds=args.checkpoint_seconds,
                allow_fast_wall=args.allow_fast_wall, checkpoint_interval=args.checkpoint_interval)


def _cmd_run(args):
    from .experiments.setups import setup_from_dict
    from .runner.assembly import run_standalone, run_yade

    out = args.out if args.out is not None else _default_out(args.scene)
    setup = setup_from_dict(args.scene, _params(args.param))
    opts = _run_options(args)
    if args.engine == "yade":
        if args.allow_overlap:
            return _usage_error("run", "--allow-overlap is for the standalone engine")
        extra = [f"--{name}={value}" for name, value in (("motion", args.motion), ("mirror_every", args.mirror_every))
                 if value is not None]
        return run_yade(setup, out, n_steps=args.steps, extra=extra, **opts)
    if args.motion is not None or args.mirror_every is not None:
        return _usage_error("run", "--motion and --mirror-every are for --engine yade (the standalone engine moves "
                                   "its grains itself)")
    if setup.name == "oedometer":
        print(f"idem-yade run oedometer (standalone engine): {setup.n_grains} grains ({setup.source}), porosity "
              f"{setup.porosity:g}, {setup.loading} control, σ_B = {setup.strength / 1e6:g} MPa → {out}", flush=True)
        if args.allow_overlap:
            opts["allow_overlap"] = True
        run = run_standalone(setup, out, n_steps=args.steps, **opts)
        if run.packing is not None:
            print(f"packing: {run.packing.summary()}")
        return _finished(run.sim, out)
    n = setup.n_steps if args.steps is None else args.steps
    print(f"idem-yade run {args.scene} (standalone engine): {n:,} steps of {setup.dt:g} s, "
          f"top wall to {n * setup.dt * setup.top_velocity * 1e3:g} mm, σ_B = {setup.strength / 1e6:g} MPa → {out}",
          flush=True)
    if args.allow_overlap:
        opts["allow_overlap"] = True
    sim = run_standalone(setup, out, n_steps=args.steps, **opts)
    return _finished(sim, out)


def _finished(sim, out):
    from .results.plots import plot_all

    paths = plot_all(out)
    t = sim.timings
    print(f"done: {sim.n_events} breakages; contact+integration {t['contact']:.1f} s, breakage {t['breakage']:.1f} s, "
          f"output {t['output']:.1f} s; {len(paths)} figures in {Path(out) / 'plots'}")
    return 0


def _cmd_resume(args):
    from .runner.assembly import resume

    print(f"idem-yade resume {args.out_dir}", flush=True)
    result = resume(args.out_dir, keep_partial=True if args.keep_partial else None)
    if isinstance(result, int):  # YADE's exit code
        return result
    return _finished(getattr(result, "sim", result), args.out_dir)  # an oedometer's programme holds its sim


def _usage_error(command, text):
    print(f"idem-yade {command}: error: {text}", file=sys.stderr)
    return 2


def _cmd_demo(args):
    from .results.fracture_demo import demo_figure

    png = demo_figure(args.out, size=args.size, seed=args.seed)
    print(f"fracture demo: {png}")
    return 0


def _cmd_warm_up(args):
    from .runner.warmup import warm_up

    print("[idem_yade] warm-up: compiling the numba kernels into their cache (about a minute, once)", flush=True)
    print(f"[idem_yade] warm-up done in {warm_up():.1f} s", flush=True)
    return 0


def _cmd_sweep(args):
    from .ensemble import orientation_study

    seen = set()
    for seed in args.orientation_seeds:
        if seed in seen:
            return _usage_error("sweep", f"--orientation-seeds must be distinct: {seed} is given twice "
                                         f"({' '.join(map(str, args.orientation_seeds))})")
        seen.add(seed)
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
    parser = _Parser(
        prog="idem-yade",
        description="Graph-based 3D breakage of image-based particles (Amir Hosseini & Tahmasebi) for YADE.",
        epilog="--debug (anywhere on the line): log at INFO level and show the full traceback of an error.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)

    p = sub.add_parser("plot", help="write the PNG figures of one or more runs to OUT_DIR/plots/",
                       description="Write the figures of a run (Figs. 11, 15-19, 21) to OUT_DIR/plots/*.png.")
    p.add_argument("out_dirs", nargs="+", type=Path, metavar="OUT_DIR", help="output directory of a run")
    p.add_argument("--orientation-study", type=Path, metavar="PNG", default=None,
                   help="also plot the shape distributions over all given runs (Figs. 22-23) to PNG")
    p.set_defaults(func=_cmd_plot)

    r = sub.add_parser("run", help="run an experiment (the paper's, your grain between plates, an oedometer) and "
                                   "plot it", add_help=False,
                       description="Run the three-particle compression, the single-sphere crushing, the crushing "
                                   "of your own grain image between plates or the oedometric compression of a "
                                   "crushable pack (standalone engine, or YADE with --engine yade), then write the "
                                   "figures. 'idem-yade run EXPERIMENT --help' lists its parameters.")
    r.add_argument("-h", "--help", action=_RunHelp,
                   help="show this help and, after EXPERIMENT, its parameters with their defaults and units")
    r.add_argument("scene", choices=tuple(_SCRIPTS), metavar="EXPERIMENT",
                   help=f"one of {', '.join(_SCRIPTS)}")
    r.add_argument("--out", type=Path, default=None, metavar="DIR", help="output directory (default out/<scene>)")
    r.add_argument("--engine", choices=("standalone", "yade"), default="standalone")
    r.add_argument("--param", nargs=2, action="append", default=[], metavar=("NAME", "VALUE"),
                   help="override a parameter, e.g. --param strength 45e6 --param grain_voxels 32 "
                        "(or --param strength=45e6); run EXPERIMENT --help lists them")
    r.add_argument("--steps", type=_steps, default=None,
                   help="steps to run (0: none; default: to the target displacement)")
    _run_flags(r)
    r.set_defaults(func=_cmd_run)

    c = sub.add_parser("resume", help="continue a run from its last checkpoint",
                       description="Continue the run in OUT_DIR (standalone or YADE) from its last checkpoint, "
                                   "appending to its timeseries.h5: the result is that of an uninterrupted run.")
    c.add_argument("out_dir", type=Path, metavar="OUT_DIR")
    c.add_argument("--keep-partial", action="store_true",
                   help="for an interrupted overwrite: replace the old run even if this one stops early")
    c.set_defaults(func=_cmd_resume)

    w = sub.add_parser("sweep", help="the orientation study (Figs. 22-23): one run per initial orientation",
                       description="Run the experiment once per orientation seed (in parallel on Dask), "
                                   "then plot the shape-descriptor distributions.")
    w.add_argument("scene", choices=("three-particle",))
    w.add_argument("--orientation-seeds", type=int, nargs="+", default=[0, 1, 2, 3], metavar="SEED")
    w.add_argument("--out", type=Path, default=None, metavar="DIR")
    w.add_argument("--param", nargs=2, action="append", default=[], metavar=("NAME", "VALUE"))
    w.add_argument("--steps", type=_steps, default=None)
    w.add_argument("--workers", type=_count("--workers", 0), default=2,
                   help="local Dask workers (0: run one after another here)")
    w.add_argument("--scheduler", default=None, help="address of a running Dask scheduler (instead of a local cluster)")
    w.add_argument("--overwrite", action="store_true")
    w.set_defaults(func=_cmd_sweep)

    d = sub.add_parser("demo", help="draw the fracture method on one grain (stress, path, sheets, fragments)",
                       description="Break one angular grain under three loads and draw the steps of the method "
                                   "on sections: the Boussinesq stress (log scale), the Dijkstra path, the sheet "
                                   "and the fragments.")
    d.add_argument("out", type=Path, metavar="PNG")
    d.add_argument("--size", type=_count("--size", 8), default=48, help="voxels across the grain")
    d.add_argument("--seed", type=_count("--seed", 0), default=3, help="seed of the grain's shape")
    d.set_defaults(func=_cmd_demo)

    u = sub.add_parser("warm-up", help="compile the numba kernels once, into their on-disk cache",
                       description="Run a tiny scene through every numba kernel, so that numba's cache "
                                   "(__pycache__ beside the sources) holds them and no later run compiles "
                                   "(tools/setup.sh does this).")
    u.set_defaults(func=_cmd_warm_up)
    return parser


def _run_flags(p):
    p.add_argument("--overwrite", action="store_true",
                   help="replace the outputs of an earlier run in DIR, once the new run is complete")
    p.add_argument("--keep-partial", action="store_true",
                   help="with --overwrite: replace the old run also when the new one stops early")
    p.add_argument("--allow-large-dt", action="store_true", help="run even if dt is above the critical time step")
    p.add_argument("--allow-overlap", action="store_true", help="start even if grains overlap (standalone engine)")
    p.add_argument("--allow-fast-wall", action="store_true",
                   help="run even if the top wall moves more than 0.05 of the smallest grain in one step")
    p.add_argument("--motion", choices=("newton", "engine"), default=None,
                   help="with --engine yade: who moves the grains, YADE's NewtonIntegrator (newton, the default) or "
                        "our integrator with the states written into YADE (engine: the standalone engine's speed)")
    p.add_argument("--mirror-every", type=_count("--mirror-every", 1), default=None, metavar="STEPS",
                   help="with --engine yade --motion engine: steps between writes of the states into YADE")
    p.add_argument("--checkpoint-every", type=_count("--checkpoint-every", 1), default=None, metavar="STEPS",
                   help="write DIR/checkpoint.h5 every STEPS steps (also at Ctrl-C, SIGTERM and the end)")
    p.add_argument("--checkpoint-seconds", type=_seconds, default=600.0, metavar="S",
                   help="write a checkpoint every S seconds of wall time (default 600; none: by steps only)")
    p.add_argument("--checkpoint-interval", type=lambda t: _seconds(t, "--checkpoint-interval"), default=None,
                   metavar="S", help="write a checkpoint every S seconds of simulated time")


def main(argv=None):
    """Entry point of ``idem-yade`` and ``python3 -m idem_yade``; returns the exit code."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    args = parser.parse_args(_split_params(argv))
    rc = _main(args, debug)
    from .results._oserrors import exit_now, hdf5_abandoned

    if hdf5_abandoned():  # a file whose write failed: HDF5 would crash at exit
        exit_now(rc)
    return rc


def _main(args, debug):
    if debug:
        import logging

        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
        return args.func(args)
    try:
        return args.func(args)
    except NotImplementedError as exc:
        print(f"idem-yade {args.command}: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError, MemoryError) as exc:  # FileNotFoundError, FileExistsError, a failed write, ...
        print(f"idem-yade {args.command}: error: {_with_hints(str(exc))} (--debug shows the traceback)",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        from .results.checkpoint import RunInterrupted

        if isinstance(exc, RunInterrupted):
            out = getattr(args, "out", None) or getattr(args, "out_dir", None)
            print(f"idem-yade {args.command}: {exc}; continue with: idem-yade resume {out}", file=sys.stderr)
            return exc.exit_code
        print(f"idem-yade {args.command}: interrupted", file=sys.stderr)
        return 130
