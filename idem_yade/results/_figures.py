"""The figure frame shared by the plots (:mod:`.plots`, :mod:`.pack_plots`): an Agg figure titled with the run's parameters, and saving it.

Contract: :func:`figure` makes a ``Figure`` (no pyplot, no display) with a grid of axes
and a two-line title (the figure's name, then :func:`~idem_yade.results._format.caption`
of the run's parameters); :func:`save` writes it as PNG at :data:`DPI`, making the folder.
"""

from __future__ import annotations

from matplotlib.figure import Figure

from ._format import caption

__all__ = ["DPI", "figure", "save"]

#: Resolution of every PNG the plots write, dots per inch.
DPI = 130


def figure(title, params, *, ncols=1, nrows=1, size=(7.0, 4.5), sharex=False, **kw):
    """``(fig, axes)``: a constrained-layout figure of ``nrows × ncols`` axes (a 2-D array), titled."""
    fig = Figure(figsize=size, layout="constrained")
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False, **kw)
    fig.suptitle(f"{title}\n{caption(params)}", fontsize=10)
    return fig, axes


def save(fig, path):
    """Write ``fig`` to ``path`` (a ``pathlib.Path``) as PNG, making its folder; returns the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path
