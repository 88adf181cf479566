"""Results: what a run writes and how to read and look at it (docs/design.md §7).

Contract: a :class:`Recorder` takes snapshots (world frame, SI) and writes
``<out>/timeseries.h5`` (one row per output step, per-grain state, contacts, shapes,
breakage events; flushed as it goes) and ``<out>/vtk/`` (a triangle surface per grain
per snapshot and a ``.pvd`` series for ParaView). :mod:`~idem_yade.results.analysis`
reads them back as numpy arrays in SI units; :mod:`~idem_yade.results.plots` draws the
paper's figures into ``<out>/plots/``; :mod:`~idem_yade.results.render` draws 3D
renderings of the grains there (off-screen, VTK); :mod:`~idem_yade.results.fracture_demo`
draws the method on one grain.
"""

from .analysis import breakage_summary, load_events, load_run, load_timeseries
from .output import Recorder, Snapshot
from .plots import plot_all, plot_orientation_study

__all__ = [
    "Recorder",
    "Snapshot",
    "load_run",
    "load_timeseries",
    "load_events",
    "breakage_summary",
    "plot_all",
    "plot_orientation_study",
]
