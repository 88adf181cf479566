"""Ensembles of independent runs (orientations, seeds, strengths) on Dask (DESIGN.md §8).

Contract: each member is one standalone simulation written to its own output folder;
members run in parallel on a ``dask.distributed`` cluster — a local one by default, or
any scheduler given by address — or one after another in this process (``workers=0``).
"""

from __future__ import annotations

import logging
import numbers
from pathlib import Path

__all__ = ["run_member", "run_ensemble", "orientation_study"]

log = logging.getLogger(__name__)


def run_member(scene, params, out_dir, n_steps=None, overwrite=False):
    """Run one member (in a worker process); returns ``(out_dir, n_breakages)``."""
    from .experiments.setups import setup_from_dict
    from .results.plots import plot_all
    from .runner.assembly import run_standalone

    setup = setup_from_dict(scene, params)
    sim = run_standalone(setup, out_dir, overwrite=overwrite, progress=False, n_steps=n_steps)
    plot_all(out_dir)
    return str(out_dir), len(sim.events)


def run_ensemble(members, *, workers=2, scheduler=None):
    """Run ``members`` (a list of ``(scene, params, out_dir, n_steps, overwrite)``); return their results in order."""
    if workers == 0 and scheduler is None:
        return [run_member(*m) for m in members]
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        client = Client(scheduler)
        cluster = None
    else:
        if int(workers) < 1:
            raise ValueError(f"workers must be >= 0, got {workers!r}")
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    try:
        futures = [client.submit(run_member, *m, pure=False) for m in members]
        return client.gather(futures)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def orientation_study(scene, out_dir, *, seeds, params=None, n_steps=None, workers=2, scheduler=None,
                      overwrite=False):
    """The paper's orientation study (Figs. 22–23): one run per ``orientation_seed``.

    Writes ``out_dir/orientation_<seed>/`` per run and ``out_dir/orientation_study.png``
    (shape-descriptor distributions over the runs); returns the PNG's path. The seeds
    (distinct whole numbers) and every member's parameters are checked before any run
    starts.
    """
    from .results.plots import plot_orientation_study

    seeds = list(seeds)
    if not seeds:
        raise ValueError("the orientation study needs at least one orientation seed")
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, numbers.Integral) or s < 0:
            raise ValueError(f"orientation seeds must be whole numbers >= 0, got {s!r}")
    seeds = [int(s) for s in seeds]
    dup = sorted({s for s in seeds if seeds.count(s) > 1})
    if dup:
        raise ValueError(f"orientation seeds must be distinct (each is one run folder): {dup} given more than once "
                         f"in {seeds}")
    from .experiments.setups import setup_from_dict
    from .results.output import check_output_dir

    out_dir = Path(out_dir)
    for seed in seeds:  # every member's parameters and folder, before the first run
        setup_from_dict(scene, dict(params or {}, orientation_seed=seed))
        check_output_dir(out_dir / f"orientation_{seed}", overwrite)
    out_dir.mkdir(parents=True, exist_ok=True)
    members = []
    for seed in seeds:
        p = dict(params or {})
        p["orientation_seed"] = seed
        members.append((scene, p, out_dir / f"orientation_{seed}", n_steps, overwrite))
    results = run_ensemble(members, workers=workers, scheduler=scheduler)
    for path, n in results:
        log.info("%s: %d breakages", path, n)
    return plot_orientation_study([r[0] for r in results], out_dir / "orientation_study.png",
                                  labels=[f"seed {s}" for s in seeds])
