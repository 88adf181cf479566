"""Colours of the grains, one per original grain: the same in the renderings, the YADE view and the plots.

Contract: :func:`grain_colour` maps an original grain's id to an RGB triple in [0, 1];
no imports beyond the standard library, so any module (the YADE host included) can use it.
"""

from __future__ import annotations

__all__ = ["GRAIN_PALETTE", "FINE_SHADE", "body_colour", "grain_colour"]

#: matplotlib's tab10 colours, then their light tab20 companions; ids cycle through the 20.
GRAIN_PALETTE = (
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
    "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf",
    "#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5",
    "#c49c94", "#f7b6d2", "#c7c7c7", "#dbdb8d", "#9edae5",
)


def grain_colour(original_id):
    """RGB in [0, 1] of an original grain: ``GRAIN_PALETTE[id % 20]``.

    Parameters
    ----------
    original_id : int
        Id of the original grain (>= 0); a fragment takes its original grain's colour.

    Returns
    -------
    tuple of float
        ``(r, g, b)``.
    """
    if isinstance(original_id, bool) or int(original_id) != original_id or original_id < 0:
        raise ValueError(f"original_id must be an integer >= 0, got {original_id!r}")
    code = GRAIN_PALETTE[int(original_id) % len(GRAIN_PALETTE)]
    return tuple(int(code[k:k + 2], 16) / 255.0 for k in (1, 3, 5))


#: Shade of a fine body (unbreakable, below the minimum fragment) relative to its grain's colour.
FINE_SHADE = 0.5


def body_colour(meta, original_id):
    """RGB in [0, 1] of a body of ``meta``: its original grain's colour (``meta["original"]``, else
    ``original_id``), in :data:`FINE_SHADE` for a fine body (``meta["kind"] == "fine"``)."""
    meta = meta or {}
    rgb = grain_colour(int(meta.get("original", original_id)))
    if meta.get("kind") == "fine":
        return tuple(FINE_SHADE * c for c in rgb)
    return rgb
