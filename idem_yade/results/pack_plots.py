"""Figures of an oedometer run: the compression curve, the gradings, relative breakage, the state of the pack.

Contract: :func:`plot_oedometer` reads the ``oedometer`` table of a run's
``timeseries.h5`` (:func:`idem_yade.results.pack.load_oedometer`) and writes PNGs to
``<out>/plots/``; nothing here runs a simulation. :func:`idem_yade.results.plots.plot_all`
calls it for every run that has the table. Figures are built on
:class:`matplotlib.figure.Figure` (Agg), titled with the run's parameters.

- ``oedometer_compression.png``: void ratio against log vertical stress (the yield of the
  curve: where crushing starts, marked with the bilinear yield stress and the stress of the
  first breakage; dotted, the loading envelope, the largest stress so far), and stress
  against axial strain;
- ``oedometer_grading.png``: the grading curves as the test goes (initial, at a few
  strains, final) beside the ultimate fractal grading (D = 2.5);
- ``oedometer_breakage.png``: B_r against vertical stress and against strain, grain count
  and mass of fines;
- ``oedometer_state.png``: coordination number, inertial number and the ratio of kinetic
  energy to the work of the walls (the quasi-static checks) against strain.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from . import _figures
from . import analysis as _an
from . import pack as _pack

__all__ = ["plot_oedometer", "OEDOMETER_PLOTS"]

log = logging.getLogger(__name__)

#: The files :func:`plot_oedometer` writes in ``<out>/plots/``.
OEDOMETER_PLOTS = ("oedometer_compression.png", "oedometer_grading.png", "oedometer_breakage.png",
                   "oedometer_state.png")



def _figure(title, params, ncols, size):
    """A titled figure of one row of ``ncols`` axes (:func:`._figures.figure`)."""
    fig, axes = _figures.figure(title, params, ncols=ncols, size=size)
    return fig, axes[0]


_save = _figures.save


def _first_break(t):
    hit = np.flatnonzero(t["broken"] > 0)
    return int(hit[0]) if hit.size else None


def plot_oedometer(out_dir, *, label=None, compare=()):
    """Write the oedometer figures of a run (:data:`OEDOMETER_PLOTS`); returns their paths.

    Parameters
    ----------
    out_dir : str or Path
        The run's output directory.
    label : str or None
        Legend name of this run in the compression figure (default: its loading rate).
    compare : sequence of (str or Path, str)
        Other oedometer runs ``(out_dir, label)`` drawn beside this one in the compression
        figure (e.g. the same test at another loading rate).
    """
    out = Path(out_dir)
    t, attrs = _pack.load_oedometer(out)
    params = _an.load_params(out)
    plots = out / "plots"
    if t["step"].size == 0:
        raise ValueError(f"{out} has no oedometer row yet: nothing to plot")
    return [
        _compression(t, attrs, params, plots / OEDOMETER_PLOTS[0], label, compare),
        _grading(t, attrs, params, plots / OEDOMETER_PLOTS[1]),
        _breakage(t, params, plots / OEDOMETER_PLOTS[2]),
        _state(t, params, plots / OEDOMETER_PLOTS[3]),
    ]


def _rate_label(params):
    v = params.get("top_velocity")
    return f"{v:g} m/s" if v is not None else "this run"


def _compression(t, attrs, params, path, label, compare):
    runs = [(t, label or _rate_label(params))]
    for other, name in compare:
        runs.append((_pack.load_oedometer(other)[0], name))
    fig, (a, b, c) = _figure("Oedometric compression", params, 3, (15.0, 4.6))
    for k, (tt, name) in enumerate(runs):
        s = tt["sigma_v"]
        ok = s > 0.0
        a.semilogx(s[ok] / 1e6, tt["void_ratio"][ok], "-", lw=1.2 if k == 0 else 0.9, label=name, color=f"C{k}",
                   alpha=0.8)
        # the loading envelope: the largest stress so far (a crushing pack's stress drops at each breakage)
        env = np.maximum.accumulate(np.where(ok, s, 0.0))
        a.semilogx(env[ok] / 1e6, tt["void_ratio"][ok], ":", lw=1.0, color=f"C{k}")
        for ax in (b, c):
            ax.plot(tt["axial_strain"] * 100, s / 1e6, "-", lw=1.2 if k == 0 else 0.9, label=name, color=f"C{k}")
        kb = _first_break(tt)
        if kb is not None and s[kb] > 0.0:
            a.plot([s[kb] / 1e6], [tt["void_ratio"][kb]], "v", color=f"C{k}", ms=7,
                   label=f"first breakage ({name}), {s[kb] / 1e6:.3g} MPa")
            c.plot([tt["axial_strain"][kb] * 100], [s[kb] / 1e6], "v", color=f"C{k}", ms=7)
    ok = t["sigma_v"] > 0.0
    env = np.maximum.accumulate(np.where(ok, t["sigma_v"], 0.0))
    sy, s1, s2 = _pack.bilinear_yield(env[ok], t["void_ratio"][ok])
    if np.isfinite(sy):
        a.axvline(sy / 1e6, color="k", ls="--", lw=0.8, label=f"yield of the envelope {sy / 1e6:.3g} MPa (bilinear)")
    ends = attrs.get("stage_ends")
    if ends is not None and len(ends) > 1:
        e = np.asarray(ends, dtype=int)
        e = e[(e >= 0) & (e < t["step"].size)]
        a.plot(t["sigma_v"][e] / 1e6, t["void_ratio"][e], "ks", ms=4, mfc="none", label="end of each stage")
    a.set_xlabel("vertical stress σ_v, MPa (log)")
    a.set_ylabel("void ratio e")
    a.legend(fontsize=7)
    a.grid(True, which="both", alpha=0.3)
    b.set_xlabel("axial strain, %")
    b.set_ylabel("σ_v, MPa")
    b.grid(True, alpha=0.3)
    kb = _first_break(t)
    zoom = 3.0 * t["axial_strain"][kb] if kb is not None and t["axial_strain"][kb] > 0 else 0.2 * t["axial_strain"].max()
    c.set_xlim(0.0, zoom * 100)
    c.set_xlabel("axial strain, %  (up to the yield)")
    c.set_ylabel("σ_v, MPa")
    c.grid(True, alpha=0.3)
    if len(runs) > 1:
        b.legend(fontsize=7)
    return _save(fig, path)


def _grading(t, attrs, params, path):
    sizes = np.asarray(attrs["grading_sizes"])
    fig, (a,) = _figure("Grading curves", params, 1, (7.0, 4.8))
    g = t["grading"]
    strain = t["axial_strain"]
    n = g.shape[0]
    picks = sorted({0, n - 1} | {int(np.argmin(np.abs(strain - q * strain.max()))) for q in (0.25, 0.5, 0.75)})
    for j, k in enumerate(picks):
        a.semilogx(sizes * 1e3, g[k] * 100, "-", color=f"C{j}",
                   label=f"ε_a {strain[k] * 100:.2f} %, σ_v {t['sigma_v'][k] / 1e6:.3g} MPa, B_r {t['relative_breakage'][k]:.3f}")
    fu = _an.fractal_grading(sizes, sizes[0], sizes[-1] / 1.05, dimension=2.5)
    a.semilogx(sizes * 1e3, fu * 100, "k--", lw=1.0, label="ultimate: fractal, D = 2.5 (Einav 2007)")
    a.axvline(sizes[0] * 1e3, color="0.5", lw=0.8, ls=":", label="minimum fragment (finer: fines)")
    a.set_xlabel("size (volume-equivalent diameter), mm")
    a.set_ylabel("percent finer by mass")
    a.set_ylim(0, 102)
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=7, loc="upper left")
    return _save(fig, path)


def _breakage(t, params, path):
    fig, (a, b) = _figure("Relative breakage B_r (Einav 2007)", params, 2, (11.0, 4.4))
    ok = t["sigma_v"] > 0.0
    a.semilogx(t["sigma_v"][ok] / 1e6, t["relative_breakage"][ok], ".-", ms=3)
    a.set_xlabel("vertical stress σ_v, MPa (log)")
    a.set_ylabel("B_r")
    a.grid(True, which="both", alpha=0.3)
    b.plot(t["axial_strain"] * 100, t["relative_breakage"], "-", label="B_r")
    b.set_xlabel("axial strain, %")
    b.set_ylabel("B_r")
    c = b.twinx()
    c.plot(t["axial_strain"] * 100, t["grain_count"], "C1-", lw=1.0, label="grains")
    c.set_ylabel("grain count", color="C1")
    fines = t["mass_fines"] / t["mass_initial"]
    if np.any(fines > 0.0):
        b.plot(t["axial_strain"] * 100, fines, "C2-", lw=1.0, label="fines / initial mass")
    b.legend(fontsize=7, loc="upper left")
    b.grid(True, alpha=0.3)
    return _save(fig, path)


def _state(t, params, path):
    fig, (a, b) = _figure("State of the pack: contacts and the quasi-static checks", params, 2, (11.0, 4.4))
    x = t["axial_strain"] * 100
    a.plot(x, t["coordination_number"], label="Z, grain–grain contacts per grain")
    a.plot(x, t["mechanical_coordination_number"], label="Z_m, without rattlers (Thornton 2000)")
    a.set_xlabel("axial strain, %")
    a.set_ylabel("coordination number")
    a.legend(fontsize=7)
    a.grid(True, alpha=0.3)
    i_n = t["inertial_number"]
    ok = np.isfinite(i_n) & (i_n > 0.0)
    b.semilogy(x[ok], i_n[ok], label="inertial number I = ε̇ d √(ρ/σ_v)")
    kw = t["kinetic_to_work"]
    ok = np.isfinite(kw) & (kw > 0.0)
    b.semilogy(x[ok], kw[ok], label="kinetic energy / work of the walls")
    b.axhline(1e-3, color="k", lw=0.8, ls="--", label="I = 1e-3 (quasi-static below)")
    b.set_xlabel("axial strain, %")
    b.legend(fontsize=7)
    b.grid(True, which="both", alpha=0.3)
    return _save(fig, path)
