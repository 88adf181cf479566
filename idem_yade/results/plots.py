"""Figures of a run (the paper's Figs. 11, 15-19, 21) and of an orientation study (Figs. 22-23), as PNG files.

Contract: every function reads what :class:`idem_yade.results.output.Recorder` wrote (through
:mod:`idem_yade.results.analysis`) and writes PNGs; nothing here runs or changes a
simulation. Figures are built on :class:`matplotlib.figure.Figure` with the Agg
canvas, so no GUI backend and no pyplot global state are involved. Each figure's
title states the run's parameters (σ_B, K, μ, dt, loading rate) read from the
``params`` of the time series.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from . import analysis as _an
from . import _figures
from ._format import caption, num as _num, prefix as _prefix
from .analysis import SHAPE_FIELDS

__all__ = ["plot_all", "plot_figure", "plot_orientation_study", "pdf_with_standard_error", "PLOT_NAMES", "caption"]

log = logging.getLogger(__name__)

#: File names (in ``<out>/plots/``) that :func:`plot_all` writes, by figure of the paper.
PLOT_NAMES = {
    "force_displacement.png": "Fig. 11",
    "grain_count_mass_fraction.png": "Fig. 15",
    "displacement_kinetic_energy.png": "Fig. 16",
    "euler_angles.png": "Fig. 17",
    "interparticle_force.png": "Fig. 18",
    "force_chains.png": "Fig. 19",
    "shape_descriptors.png": "Fig. 21",
    "shape_distributions.png": "Fig. 21",
    "grading_curves.png": "grading curves (fines as the smallest class)",
    "breakage_fines.png": "relative breakage B_r and fines",
    "energy_account.png": "energy account",
}

#: Descriptor -> (label, factor from SI to the plotted unit). The first six are the paper's
#: Figs. 21 and 23 (Eqs. 17-20, surface area and volume); the others are ours.
_SHAPE_LABELS = {
    "aspect_ratio": ("aspect ratio, max/min box side (Eq. 19)", 1.0),
    "elongation": ("elongation L/S (Eq. 17)", 1.0),
    "roughness": ("roughness A/V (Eq. 18), 1/mm", 1e-3),
    "sphericity": ("sphericity (Eq. 20)", 1.0),
    "surface_area": ("surface area, mm²", 1e6),
    "volume": ("volume, mm³", 1e9),
    "elongation_li": ("L/I (not the paper's)", 1.0),
    "flatness": ("flatness I/S (not the paper's)", 1.0),
    "convexity": ("convexity V/V_hull (not the paper's)", 1.0),
    "hull_area_ratio": ("area / hull area (not the paper's)", 1.0),
}
#: The six panels of Figs. 21 and 23, in the paper's Fig. 23 order.
_SHAPE_PLOTTED = ("aspect_ratio", "elongation", "roughness", "sphericity", "surface_area", "volume")


_figure = _figures.figure
_save = _figures.save


def _xaxis(series):
    """The abscissa of a run: top-wall displacement (mm) if recorded, else time."""
    d = series.get("top_displacement")
    if d is not None and d.size and np.all(np.isfinite(d)) and np.ptp(d) > 0:
        f, u = _prefix(d, "m", allowed=("m", "µ"))
        return d * f, f"top-wall displacement ({u})"
    t = series["time"]
    f, u = _prefix(t, "s")
    return t * f, f"time ({u})"


def _event_x(run, x):
    """Abscissa of every breakage event, interpolated from the output steps."""
    ev = run.events
    if not ev or not ev["step"].size or x.size == 0:
        return np.zeros(0)
    return np.interp(ev["step"].astype(float), run.series["step"].astype(float), x)


def _mark_events(ax, ex, *, label=True):
    for k, xe in enumerate(ex):
        ax.axvline(xe, color="tab:red", lw=0.8, ls=":", alpha=0.8,
                   label="breakage event" if (label and k == 0) else None)


def _min_span(ax, span):
    """Widen the y-range to at least ``span`` around its middle (no magnified round-off noise)."""
    lo, hi = ax.get_ylim()
    if hi - lo < span:
        mid = 0.5 * (lo + hi)
        ax.set_ylim(mid - 0.5 * span, mid + 0.5 * span)
    ax.ticklabel_format(axis="y", useOffset=False)


def _empty(ax, text):
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


# ---------------------------------------------------------------------------
# the figures of one run
# ---------------------------------------------------------------------------

def _plot_force(run, path):
    s = run.series
    x, xl = _xaxis(s)
    fig, ax = _figure("Top- and bottom-wall force (Fig. 11)", run.params)
    ax = ax[0, 0]
    ax.plot(x, s["top_force"], color="tab:blue", lw=1.5, label="top wall")
    if np.isfinite(s["bottom_force"]).any():
        ax.plot(x, s["bottom_force"], color="tab:orange", lw=1.0, ls="--", label="bottom wall")
    _mark_events(ax, _event_x(run, x))
    f = s["top_force"]
    if np.isfinite(f).any():
        k = int(np.nanargmax(f))
        ax.plot(x[k], f[k], "v", color="k", ms=6, label=f"peak {f[k]:.3g} N")
    ax.set_xlabel(xl)
    ax.set_ylabel("force on the wall (N)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def _plot_count_mass(run, path):
    s = run.series
    x, xl = _xaxis(s)
    fig, ax = _figure("Number of grains and mass fractions (Fig. 15)", run.params, nrows=2, sharex=True,
                      size=(7.0, 6.0))
    ex = _event_x(run, x)
    a = ax[0, 0]
    a.step(x, s["grain_count"], where="post", color="k", lw=1.5)
    _mark_events(a, ex)
    a.set_ylabel("number of grains")
    a.yaxis.get_major_locator().set_params(integer=True)
    a.grid(alpha=0.3)
    if ex.size:
        a.legend(loc="upper left", fontsize=8)
    a = ax[1, 0]
    a.step(x, s["mass_fraction_max"], where="post", color="tab:red", label="max")
    a.step(x, s["mass_fraction_mean"], where="post", color="k", label="mean")
    a.step(x, s["mass_fraction_min"], where="post", color="tab:blue", label="min")
    _mark_events(a, ex, label=False)
    a.set_ylabel("mass fraction\n(grain mass / mass of its original grain)")
    a.set_ylim(0.0, 1.08)
    a.set_xlabel(xl)
    a.grid(alpha=0.3)
    a.legend(loc="best", fontsize=8)
    return _save(fig, path)


def _plot_disp_energy(run, path):
    s = run.series
    x, xl = _xaxis(s)
    fig, ax = _figure("Mean displacement and kinetic energy of the grains (Fig. 16)", run.params, nrows=2,
                      sharex=True, size=(7.0, 6.0))
    ex = _event_x(run, x)
    a = ax[0, 0]
    f, u = _prefix(s["mean_displacement"], "m", allowed=("m", "µ", "n"))
    a.plot(x, s["mean_displacement"] * f, color="k", lw=1.5)
    _mark_events(a, ex)
    a.set_ylim(bottom=0.0)
    a.set_ylabel(f"mean displacement ({u})")
    a.grid(alpha=0.3)
    if ex.size:
        a.legend(loc="upper left", fontsize=8)
    a = ax[1, 0]
    f, u = _prefix(s["kinetic_energy"], "J", allowed=("", "m", "µ", "n", "p"))
    a.plot(x, s["kinetic_energy"] * f, color="0.75", lw=4.0, label="total", zorder=1)
    a.plot(x, s["kinetic_energy_translational"] * f, color="tab:blue", lw=1.0, ls="--", label="translational")
    a.plot(x, s["kinetic_energy_rotational"] * f, color="tab:green", lw=1.0, ls="-.", label="rotational")
    _mark_events(a, ex, label=False)
    top = float(np.nanmax(s["kinetic_energy"])) * f if np.isfinite(s["kinetic_energy"]).any() else 0.0
    a.set_ylim(0.0, 1.25 * top if top > 0 else 1.0)  # room for the legend above the curves
    a.set_ylabel(f"kinetic energy ({u})")
    a.set_xlabel(xl)
    a.grid(alpha=0.3)
    a.legend(loc="upper right", fontsize=8, ncol=3)
    return _save(fig, path)


def _fig17_grains(run, limit=6):
    """Columns of ``series/euler`` to draw, bottom grain first, and their labels (at most ``limit``)."""
    originals = np.atleast_1d(np.asarray(run.attrs.get("original_ids", []))).astype(np.int64)
    z0 = np.asarray(run.attrs.get("original_initial_pos", np.zeros((originals.size, 3))), dtype=float).reshape(-1, 3)
    order = np.argsort(z0[:, 2], kind="stable") if z0.shape[0] == originals.size else np.arange(originals.size)
    if order.size > limit:
        order = order[np.unique(np.rint(np.linspace(0, order.size - 1, limit)).astype(int))]
    names = ("bottom", "middle", "top") if originals.size == 3 else None
    labels = [f"{names[k]} grain ({int(originals[o])})" if names else f"grain {int(originals[o])}"
              for k, o in enumerate(order)]
    return order, labels, originals.size


def _plot_euler(run, path):
    s = run.series
    x, xl = _xaxis(s)
    eul = s.get("euler")
    order, labels, n_orig = _fig17_grains(run)
    rows = max(1, len(order))
    every, interval = run.params.get("output_every"), run.params.get("output_interval")
    per = (f"per output interval ({int(every):,} steps)" if isinstance(every, (int, float)) else
           f"per output interval ({interval * 1e6:.3g} µs)" if isinstance(interval, (int, float)) else
           "per output interval")
    more = f"; {len(order)} of {n_orig} original grains" if n_orig > len(order) else ""
    fig, ax = _figure("Rotation of each original grain (Fig. 17): (a-c) per step, (d-f) since the start" + more,
                      run.params, nrows=rows, ncols=2, sharex=True, size=(10.0, 1.2 + 2.3 * rows))
    ex = _event_x(run, x)
    names = [f"{c} about {axis} (paper: {_an.PAPER_AXIS_NAMES[axis]})" for c, axis in zip("αβγ", "xyz")]
    colours = ("tab:blue", "tab:orange", "tab:green")
    for r in range(rows):
        left, right = ax[r, 0], ax[r, 1]
        if eul is None or eul.size == 0 or not len(order):
            _empty(left, "no grains")
            _empty(right, "no grains")
            continue
        o = order[r]
        e = eul[:, o, :]
        inc = np.degrees(_an.rotation_increments(e))
        for c in range(3):
            left.plot(x, inc[:, c], lw=0.8, color=colours[c], alpha=0.8)
        left.plot(x, np.degrees(_an.mean_rotation_increment(e)), lw=1.8, color="k",
                  label="mean of |Δα|, |Δβ|, |Δγ|")
        for c in range(3):
            ok = np.isfinite(e[:, c])
            y = np.full(e.shape[0], np.nan)
            y[ok] = np.degrees(np.unwrap(e[ok, c]))
            right.plot(x, y, lw=1.4, color=colours[c], label=names[c])
        for a in (left, right):
            _mark_events(a, ex, label=False)
            a.grid(alpha=0.3)
        left.set_ylabel(f"{labels[r]}\n{per} (°)", fontsize=8)
        right.set_ylabel("since the start (°)", fontsize=8)
        _min_span(left, 0.2)
        _min_span(right, 2.0)
    if eul is not None and eul.size and len(order):
        ax[0, 0].legend(loc="upper left", fontsize=7)
        ax[0, 1].legend(loc="upper left", fontsize=7)
        ax[0, 0].set_title("per step: thin lines Δα, Δβ, Δγ (colours as on the right)", fontsize=8)
        ax[0, 1].set_title("extrinsic x-y-z Euler angles of the material rotation", fontsize=8)
    ax[-1, 0].set_xlabel(xl)
    ax[-1, 1].set_xlabel(xl)
    return _save(fig, path)


def _plot_contact_force(run, path):
    s = run.series
    x, xl = _xaxis(s)
    fig, ax = _figure("Inter-particle contact force (Fig. 18)", run.params, nrows=2, sharex=True,
                      size=(7.0, 6.0), height_ratios=[2, 1])
    ex = _event_x(run, x)
    a = ax[0, 0]
    a.plot(x, s["mean_contact_force"], color="k", lw=1.5, label="mean")
    a.plot(x, s["max_contact_force"], color="tab:purple", lw=1.0, ls="--", label="max")
    _mark_events(a, ex)
    a.set_ylabel("grain–grain contact force (N)")
    a.grid(alpha=0.3)
    a.legend(loc="best", fontsize=8)
    a = ax[1, 0]
    a.step(x, s["n_contacts"], where="post", color="k", label="grain–grain")
    a.step(x, s["n_wall_contacts"], where="post", color="tab:gray", ls="--", label="grain–wall")
    a.yaxis.get_major_locator().set_params(integer=True)
    a.set_ylabel("contacts")
    a.set_xlabel(xl)
    a.grid(alpha=0.3)
    a.legend(loc="best", fontsize=8)
    return _save(fig, path)


def _radii(run, ids):
    """Equivalent-sphere radius (m) of grains from the shapes table; NaN if unknown."""
    sh = run.shapes
    r = np.full(len(ids), np.nan)
    if sh and sh["id"].size:
        order = np.argsort(sh["id"])
        k = np.clip(np.searchsorted(sh["id"][order], ids), 0, sh["id"].size - 1)
        hit = sh["id"][order][k] == ids
        r[hit] = 0.5 * sh["equivalent_diameter"][order][k][hit]
    return r


def _plot_force_chains(run, path):
    import matplotlib
    from matplotlib.cm import ScalarMappable

    s = run.series
    f = s["top_force"]
    k_peak = int(np.nanargmax(f)) if np.isfinite(f).any() else 0
    picks = [("peak force", k_peak), ("last step", s["step"].size - 1)]
    fig, ax = _figure("Force chains (Fig. 19): contacts carrying at least the mean grain–grain force",
                      run.params, nrows=2, ncols=2, size=(7.5, 8.5))
    data = []
    fmax = 0.0
    for _, k in picks:
        step = int(s["step"][k])
        g, c = _an.rows_at_step(run.grains, step), _an.rows_at_step(run.contacts, step)
        data.append((g, c))
        if c and c["force"].size:
            fmax = max(fmax, float(np.linalg.norm(c["force"], axis=1).max()))
    fmax = fmax or 1.0
    cmap = matplotlib.colormaps["plasma_r"]
    norm = matplotlib.colors.Normalize(0.0, fmax)
    x_disp, x_label = _xaxis(s)
    x_unit = x_label[x_label.rfind("(") + 1 : -1] if x_label.endswith(")") else ""
    wall_normal = np.asarray(run.attrs.get("wall_normal", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
    domain = run.params.get("domain")
    domain = np.asarray(domain, dtype=float) * 1e3 if domain is not None else None
    for row, ((what, k), (g, c)) in enumerate(zip(picks, data)):
        step = int(s["step"][k])
        pos = {int(i): p for i, p in zip(g.get("id", []), g.get("pos", []))}
        for col, (h, hname) in enumerate(((0, "x"), (1, "y"))):
            a = ax[row, col]
            a.set_aspect("equal")
            a.set_xlabel(f"{hname} (mm)")
            a.set_ylabel("z (mm)")
            if g and g["id"].size:
                r = _radii(run, g["id"])
                for p, rr, oid in zip(g["pos"], r, g["original_id"]):
                    if np.isfinite(rr):
                        a.add_patch(Circle((p[h] * 1e3, p[2] * 1e3), rr * 1e3, facecolor=f"C{int(oid) % 10}",
                                           alpha=0.18, edgecolor=f"C{int(oid) % 10}", lw=0.8))
                a.plot(g["pos"][:, h] * 1e3, g["pos"][:, 2] * 1e3, "k.", ms=4)
            if "wall_pos" in s:
                for w in range(wall_normal.shape[0]):
                    if abs(wall_normal[w, 2]) > 0.99:
                        a.axhline(s["wall_pos"][k, w, 2] * 1e3, color="0.25", lw=2.5)
            if not c or c["force"].size == 0:
                _empty(a, "no contacts")
            else:
                mag = np.linalg.norm(c["force"], axis=1)
                chain = _an.force_chains(c["force"], c["wall"], include_walls=True)
                segs, widths, colors = [], [], []
                for pair, wall, point, fm, ch in zip(c["pair"], c["wall"], c["point"], mag, chain):
                    a0 = pos.get(int(pair[0]))
                    b0 = point if wall else pos.get(int(pair[1]))
                    if a0 is None or b0 is None:
                        continue
                    segs.append([(a0[h] * 1e3, a0[2] * 1e3), (b0[h] * 1e3, b0[2] * 1e3)])
                    widths.append(1.0 + 7.0 * fm / fmax if ch else 0.8)
                    colors.append(cmap(norm(fm)) if ch else (0.55, 0.55, 0.55, 0.9))
                a.add_collection(LineCollection(segs, linewidths=widths, colors=colors, capstyle="round", zorder=3))
            if domain is not None:
                a.set_xlim(domain[0][h], domain[1][h])
                a.set_ylim(domain[0][2], domain[1][2])
            else:
                a.autoscale_view()
                a.margins(0.08)
            if col == 0:
                force = f"{s['top_force'][k]:.3g} N, " if np.isfinite(s["top_force"][k]) else ""
                a.set_title(f"{what}: {force}{x_disp[k]:.3g} {x_unit}", fontsize=9, loc="left")
            else:
                a.set_title(f"step {step}", fontsize=9, loc="right")
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.5, label="contact force (N)")
    fig.supxlabel("coloured: chains, width ∝ force; grey: below the mean; dots: centroids; "
                  "discs: equivalent spheres; dark lines: walls", fontsize=8, color="0.3")
    return _save(fig, path)

def _shape_per_step(run):
    """Descriptors of the grains alive at each output step: (steps, {name: list of arrays}, masses)."""
    g, sh = run.grains, run.shapes
    steps = run.series["step"]
    out = {name: [] for name in SHAPE_FIELDS}
    masses = []
    if not g or not sh or sh["id"].size == 0:
        return steps, None, None
    order = np.argsort(sh["id"])
    sid = sh["id"][order]
    for step in steps:
        sel = g["step"] == step
        ids = g["id"][sel]
        k = np.clip(np.searchsorted(sid, ids), 0, sid.size - 1)
        hit = sid[k] == ids
        for name in SHAPE_FIELDS:
            v = np.full(ids.size, np.nan)
            v[hit] = sh[name][order][k[hit]]
            out[name].append(v)
        masses.append(g["mass"][sel])
    return steps, out, masses


def _plot_shape_evolution(run, path):
    s = run.series
    x, xl = _xaxis(s)
    fig, ax = _figure("Shape descriptors of the grains (Fig. 21): mean over grains, mass-weighted mean and range",
                      run.params, nrows=2, ncols=3, sharex=True, size=(10.5, 6.0))
    _, per, masses = _shape_per_step(run)
    ex = _event_x(run, x)
    for i, name in enumerate(_SHAPE_PLOTTED):
        a = ax[i // 3, i % 3]
        label, factor = _SHAPE_LABELS[name]
        a.set_title(label, fontsize=9)
        a.grid(alpha=0.3)
        if per is None:
            _empty(a, "no shape descriptors")
            continue
        mean, wmean, lo, hi = (np.full(x.size, np.nan) for _ in range(4))
        for k, (v, m) in enumerate(zip(per[name], masses)):
            ok = np.isfinite(v)
            if ok.any():
                v = v[ok] * factor
                mean[k] = v.mean()
                wmean[k] = np.average(v, weights=m[ok])
                lo[k], hi[k] = v.min(), v.max()
        a.fill_between(x, lo, hi, step="post", color="tab:blue", alpha=0.2, lw=0, label="min–max")
        a.step(x, mean, where="post", color="tab:blue", lw=1.6, label="mean over grains (the paper's)")
        a.step(x, wmean, where="post", color="k", lw=1.0, ls="--", label="mass-weighted mean")
        _mark_events(a, ex, label=False)
        _min_span(a, 0.05 * max(1.0, float(np.nanmax(np.abs(mean))) if np.isfinite(mean).any() else 1.0))
        if i // 3 == 1:
            a.set_xlabel(xl)
    ax[0, 0].legend(loc="best", fontsize=7)
    return _save(fig, path)


def _plot_shape_distributions(run, path):
    fig, ax = _figure("Shape descriptors of the grains at the start and at the end (Fig. 21)", run.params,
                      nrows=2, ncols=3, size=(10.5, 6.0))
    _, per, _ = _shape_per_step(run)
    for i, name in enumerate(_SHAPE_PLOTTED):
        a = ax[i // 3, i % 3]
        label, factor = _SHAPE_LABELS[name]
        a.set_xlabel(label, fontsize=9)
        a.grid(alpha=0.3)
        if per is None:
            _empty(a, "no shape descriptors")
            continue
        first, last = per[name][0] * factor, per[name][-1] * factor
        first, last = first[np.isfinite(first)], last[np.isfinite(last)]
        both = np.concatenate([first, last])
        if not both.size:
            _empty(a, "no values")
            continue
        lo, hi = float(both.min()), float(both.max())
        pad = 0.05 * (hi - lo)
        narrow = 0.05 * max(abs(lo), abs(hi), 1e-12) if factor != 1.0 else 0.05
        if hi - lo < narrow:  # a narrow spread is shown at a readable scale
            mid = 0.5 * (lo + hi)
            lo, hi, pad = mid - 0.5 * narrow, mid + 0.5 * narrow, 0.0
        bins = np.linspace(lo - pad, hi + pad, 13)
        a.hist(first, bins=bins, color="0.5", alpha=0.6)
        a.hist(last, bins=bins, histtype="step", color="tab:red", lw=1.8)
        a.ticklabel_format(axis="x", useOffset=False)
        a.yaxis.get_major_locator().set_params(integer=True)
        if i % 3 == 0:
            a.set_ylabel("number of grains")
    if per is not None:
        n0, n1 = (int(np.isfinite(per["volume"][k]).sum()) for k in (0, -1))
        fig.supxlabel(f"grey bars: start ({n0} grains); red outline: end ({n1} grains)", fontsize=8, color="0.3")
    return _save(fig, path)


# ---------------------------------------------------------------------------
# crushing past the first fracture: grading, B_r, fines, energy (issue 12)
# ---------------------------------------------------------------------------

def _grading_rows(s, n):
    """Up to ``n`` row indices spread evenly in plate travel (first and last included)."""
    x, _ = _xaxis(s)
    if x.size <= n:
        return list(range(x.size))
    targets = np.linspace(x[0], x[-1], n)
    return sorted(set(int(np.argmin(np.abs(x - t))) for t in targets))


def _plot_grading(run, path):
    s = run.series
    fig, ax = _figure("Grading curves: mass passing against size, the fines as the smallest class", run.params)
    a = ax[0, 0]
    sieves = run.attrs.get("grading_sieves")
    if sieves is None or "grading_passing" not in s or not np.isfinite(s["grading_passing"]).any():
        _empty(a, "no grading recorded (no breakage, or no grain sizes)")
        return _save(fig, path)
    sieves = np.asarray(sieves, dtype=float)
    d_min, d_max = float(run.attrs["grading_d_min"]), float(run.attrs["grading_d_max"])
    f, u = _prefix(sieves, "m", allowed=("m", "µ"))
    x, xl = _xaxis(s)
    xu = xl[xl.rfind("(") + 1 : -1] if xl.endswith(")") else ""
    rows = _grading_rows(s, 6)
    cmap = __import__("matplotlib").colormaps["viridis"]
    for k, r in enumerate(rows):
        passing = s["grading_passing"][r]
        if not np.isfinite(passing).any():
            continue
        a.step(sieves * f, 100.0 * passing, where="post", color=cmap(k / max(1, len(rows) - 1)), lw=1.6,
               label=f"{x[r]:.3g} {xu}: B_r = {s['relative_breakage'][r]:.2f}, fines {100 * passing[0]:.1f} %")
    dim = float(run.attrs.get("grading_fractal_dimension", _an.FRACTAL_DIMENSION))
    fine = np.geomspace(d_min, d_max, 200)
    a.plot(fine * f, 100.0 * _an.fractal_grading(fine, d_min, d_max, dimension=dim), "k--", lw=1.0,
           label=f"ultimate: fractal, D = {dim:g}")
    a.axvline(d_min * f, color="tab:red", lw=0.8, ls=":", label=f"minimum fragment {d_min * f:.3g} {u}")
    a.set_xscale("log")
    from matplotlib.ticker import LogLocator, ScalarFormatter

    a.xaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    a.xaxis.set_major_formatter(ScalarFormatter())
    a.xaxis.set_minor_formatter(ScalarFormatter() if np.log10(sieves[-1] / sieves[0]) < 0.5 else "")
    a.set_xlabel(f"size: volume-equivalent diameter ({u})")
    a.set_ylabel("mass passing (%)")
    a.set_ylim(0.0, 102.0)
    a.grid(alpha=0.3, which="both")
    a.legend(loc="upper left", fontsize=7)
    return _save(fig, path)


def _plot_breakage_fines(run, path):
    s = run.series
    x, xl = _xaxis(s)
    fig, ax = _figure("Relative breakage B_r (Einav 2007) and fines", run.params, nrows=2, sharex=True,
                      size=(7.0, 6.0))
    ex = _event_x(run, x)
    a = ax[0, 0]
    br = s.get("relative_breakage")
    if br is None or not np.isfinite(br).any():
        _empty(a, "no grading recorded")
    else:
        a.plot(x, br, color="k", lw=1.5)
        a.set_ylim(bottom=0.0)
    _mark_events(a, ex)
    a.set_ylabel("B_r")
    a.grid(alpha=0.3)
    if ex.size:
        a.legend(loc="upper left", fontsize=8)
    a = ax[1, 0]
    m0 = float(np.sum(run.attrs.get("original_initial_mass", [np.nan])))
    fines = s.get("fines_mass", np.zeros(x.size))
    a.plot(x, 100.0 * fines / m0, color="tab:brown", lw=1.5, label="fines")
    a.plot(x, 100.0 * s["mass_fraction_max"], color="tab:red", lw=1.0, ls="--", label="largest grain (of its original)")
    _mark_events(a, ex, label=False)
    a.set_ylabel("% of the (original grain's) mass")
    a.set_ylim(0.0, 105.0)
    a.set_xlabel(xl)
    a.grid(alpha=0.3)
    a.legend(loc="best", fontsize=8)
    return _save(fig, path)


_ENERGY_STACK = (("damping", "damping", "tab:blue"), ("friction", "friction", "tab:cyan"),
                 ("breakage", "released at breakage", "tab:purple"), ("fines", "carried away with fines", "tab:brown"),
                 ("kinetic", "kinetic", "tab:orange"), ("elastic", "elastic (contacts)", "tab:green"))


def _plot_energy(run, path):
    s = run.series
    x, xl = _xaxis(s)
    fig, ax = _figure("Energy account: where the work of the walls went", run.params)
    a = ax[0, 0]
    if "energy_wall_work" not in s or not np.isfinite(s["energy_wall_work"]).any():
        _empty(a, "no energy account recorded")
        return _save(fig, path)
    work = s["energy_wall_work"] + np.nan_to_num(s["energy_gravity_work"])
    fj, uj = _prefix(work, "J", allowed=("", "m", "µ", "n"))
    base = np.zeros(x.size)
    for key, label, color in _ENERGY_STACK:
        v = np.nan_to_num(s[f"energy_{key}"]) * fj
        a.fill_between(x, base, base + v, color=color, alpha=0.75, lw=0, label=label)
        base = base + v
    a.plot(x, work * fj, color="k", lw=1.5, label="work of the walls and gravity")
    _mark_events(a, _event_x(run, x), label=False)
    res = np.abs(s["energy_residual"])
    ok = np.isfinite(res) & (work > 0)
    if ok.any():
        worst = float(np.max(res[ok] / np.maximum(work[ok], np.max(work[ok]) * 1e-3)))
        a.set_title(f"residual (work − the terms) at most {100 * worst:.2g} % of the work", fontsize=8, loc="left")
    a.set_xlabel(xl)
    a.set_ylabel(f"energy ({uj})")
    a.grid(alpha=0.3)
    a.legend(loc="upper left", fontsize=7)
    return _save(fig, path)


_FIGURES = (
    ("force_displacement.png", _plot_force),
    ("grain_count_mass_fraction.png", _plot_count_mass),
    ("displacement_kinetic_energy.png", _plot_disp_energy),
    ("euler_angles.png", _plot_euler),
    ("interparticle_force.png", _plot_contact_force),
    ("force_chains.png", _plot_force_chains),
    ("shape_descriptors.png", _plot_shape_evolution),
    ("shape_distributions.png", _plot_shape_distributions),
    ("grading_curves.png", _plot_grading),
    ("breakage_fines.png", _plot_breakage_fines),
    ("energy_account.png", _plot_energy),
)


def plot_all(out_dir, *, renderings=True):
    """Write every figure of a run to ``<out_dir>/plots/*.png`` (see :data:`PLOT_NAMES`), then its 3D renderings.

    The renderings (``render_start.png``, ``render_first_fracture.png``,
    ``render_end.png``: :func:`idem_yade.results.render.render_run`) need the run's VTK
    series; without one, or without an X display or Xvfb to draw on (logged as a
    warning), only the figures are written.

    Parameters
    ----------
    out_dir : str or Path
        A run's output directory (holding ``timeseries.h5``).
    renderings : bool, keyword-only
        Also write the 3D renderings.

    Returns
    -------
    list of Path
        The PNG files written: the figures in :data:`PLOT_NAMES` order, then the
        renderings.

    Raises
    ------
    FileNotFoundError
        No ``timeseries.h5`` in ``out_dir``.
    ValueError
        The time series has no row yet.
    """
    run = _an.load_run(out_dir)
    if run.n_rows == 0:
        raise ValueError(f"{run.path / _an.TIMESERIES_NAME} has no output step yet: nothing to plot")
    plots = Path(out_dir) / "plots"
    written = []
    for name, fn in _FIGURES:
        written.append(fn(run, plots / name))
        log.info("wrote %s", plots / name)
    from . import pack_plots

    try:  # an oedometer run: its own figures (compression curve, gradings, B_r, the pack's state)
        written.extend(pack_plots.plot_oedometer(out_dir))
    except KeyError:
        pass
    if renderings:
        from . import render

        try:
            written.extend(render.render_run(out_dir))
        except render.RenderUnavailable as exc:
            log.warning("no 3D renderings of %s: %s", out_dir, exc)
    return written


def plot_figure(out_dir, name, path=None):
    """Write one figure of :data:`PLOT_NAMES` of a run to ``path`` (default ``<out_dir>/plots/<name>``).

    Returns the Path written; ValueError for an unknown name or a run without rows.
    """
    fns = dict(_FIGURES)
    if name not in fns:
        raise ValueError(f"unknown figure {name!r}; known: {', '.join(fns)}")
    run = _an.load_run(out_dir)
    if run.n_rows == 0:
        raise ValueError(f"{run.path / _an.TIMESERIES_NAME} has no output step yet: nothing to plot")
    return fns[name](run, Path(out_dir) / "plots" / name if path is None else Path(path))


# ---------------------------------------------------------------------------
# orientation study
# ---------------------------------------------------------------------------

def _run_label(run, out_dir):
    p = run.params
    for key in ("orientation", "orientation_deg", "label", "seed"):
        if key in p:
            v = p[key]
            if isinstance(v, (list, tuple)):
                v = ", ".join(f"{float(a):.3g}" for a in v)
            return f"{key} {v}" if key != "label" else str(v)
    return Path(out_dir).name


def pdf_with_standard_error(values, bins):
    """Histogram estimate of a probability density and its standard error per bin (Fig. 23).

    Parameters
    ----------
    values : (n,) array
        Samples (NaNs are dropped).
    bins : (k + 1,) array
        Increasing bin edges.

    Returns
    -------
    density : (k,) float64
        ``c_i / (n w_i)``, ``c_i`` the count in bin i of width ``w_i``: integrates to 1
        over the bins (values outside them are counted in ``n``).
    stderr : (k,) float64
        ``sqrt(p_i (1 - p_i) / n) / w_i`` with ``p_i = c_i / n``: the standard error of
        the density when the n samples are independent (binomial counts).
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    edges = np.asarray(bins, dtype=np.float64)
    if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError(f"bins must be at least two increasing edges, got {edges.tolist()}")
    if v.size == 0:
        raise ValueError("pdf_with_standard_error needs at least one finite value")
    counts, _ = np.histogram(v, bins=edges)
    w = np.diff(edges)
    p = counts / v.size
    return p / w, np.sqrt(p * (1.0 - p) / v.size) / w


def plot_orientation_study(out_dirs, out_png, *, labels=None):
    """Probability densities of the final grains' shape descriptors over several runs (Fig. 23).

    The final grains of all runs are pooled; each panel is the histogram estimate of the
    density of one descriptor (the paper's six: aspect ratio, elongation, roughness,
    sphericity, surface area, volume) with error bars of one standard error
    (:func:`pdf_with_standard_error`), and a rug of each run's values in its own colour
    (Fig. 22's runs side by side).

    Parameters
    ----------
    out_dirs : sequence of str or Path
        Output directories of runs that differ in the initial orientation (or any
        other parameter).
    out_png : str or Path
        The PNG to write.
    labels : sequence of str or None
        One label per run; default: the ``orientation`` parameter, else the folder name.

    Returns
    -------
    Path
    """
    dirs = [Path(d) for d in out_dirs]
    if not dirs:
        raise ValueError("plot_orientation_study needs at least one output directory")
    if labels is not None and len(labels) != len(dirs):
        raise ValueError(f"{len(labels)} labels for {len(dirs)} runs")
    runs = [_an.load_run(d) for d in dirs]
    names = list(labels) if labels is not None else [_run_label(r, d) for r, d in zip(runs, dirs)]
    finals = []
    for r in runs:
        _, per, _ = _shape_per_step(r)
        finals.append(None if per is None else {k: v[-1][np.isfinite(v[-1])] for k, v in per.items()})
    n_grains = sum(0 if f is None else f["volume"].size for f in finals)
    common = {k: v for k, v in runs[0].params.items() if all(rr.params.get(k) == v for rr in runs)}
    fig, ax = _figure(f"Orientation study (Fig. 23): probability density of the final grains' shape, "
                      f"{len(runs)} runs, {n_grains} grains", common, nrows=2, ncols=3, size=(11.0, 7.0))
    run_colours = [f"C{k % 10}" for k in range(len(runs))]
    for i, name in enumerate(_SHAPE_PLOTTED):
        a = ax[i // 3, i % 3]
        label, factor = _SHAPE_LABELS[name]
        a.set_xlabel(label, fontsize=9)
        a.grid(alpha=0.3)
        data = [np.zeros(0) if f is None else f[name] * factor for f in finals]
        pooled = np.concatenate(data) if data else np.zeros(0)
        if pooled.size == 0:
            _empty(a, "no shape descriptors")
            continue
        lo, hi = float(pooled.min()), float(pooled.max())
        if hi - lo <= 1e-9 * max(abs(lo), abs(hi), 1e-300):
            lo, hi = lo - 0.05 * max(abs(lo), 1e-12), hi + 0.05 * max(abs(hi), 1e-12)
        n_bins = int(np.clip(np.ceil(np.sqrt(pooled.size)), 4, 15))
        edges = np.linspace(lo, hi, n_bins + 1)
        dens, err = pdf_with_standard_error(pooled, edges)
        centres = 0.5 * (edges[:-1] + edges[1:])
        a.bar(centres, dens, width=np.diff(edges), color="0.75", edgecolor="0.35", lw=0.6)
        a.errorbar(centres, dens, yerr=err, fmt="none", ecolor="k", elinewidth=1.0, capsize=2.5)
        top = float(np.max(dens + err))
        for k, d in enumerate(data):  # rug: each run's grains, in its colour
            a.plot(d, np.full(d.size, -0.06 * (k + 1) * top), "|", color=run_colours[k], ms=7, mew=1.5)
        a.set_ylim(-0.06 * (len(data) + 1) * top, 1.1 * top)
        a.set_yticks([t for t in a.get_yticks() if 0.0 <= t <= 1.1 * top])  # no density ticks under the rugs
        a.axhline(0.0, color="0.3", lw=0.6)
        if i % 3 == 0:
            a.set_ylabel("probability density")
    handles = [Line2D([], [], color=c, marker="|", ls="none", ms=9, mew=1.5, label=f"{n}") for c, n in
               zip(run_colours, names)]
    ax[0, 0].legend(handles=handles, loc="upper right", fontsize=7, title="runs (rugs)", title_fontsize=7)
    fig.supxlabel("bars: density of the final grains of all runs, error bars ±1 standard error; "
                  "rugs under each panel: each run's grains", fontsize=8, color="0.3")
    out = Path(out_png)
    return _save(fig, out)
