"""What the crushable-sand community reads off an oedometer test of a pack (DESIGN.md §6).

Contract: pure functions over numpy arrays in SI units; nothing here runs a simulation.

- :func:`void_ratio` and :func:`porosity` of a box sample (solids volume, section, height);
- :func:`axial_strain`, :func:`inertial_number` (MiDi 2004; da Cruz et al. 2005:
  ``I = ε̇ d √(ρ / σ)``, quasi-static below about 1e-3);
- :func:`percentile_size`: d10, d50, d60 of a grading (the grading curve, the fractal
  ultimate grading and Einav's B_r are :func:`idem_yade.results.analysis.grading_curve`,
  :func:`~idem_yade.results.analysis.fractal_grading` and
  :func:`~idem_yade.results.analysis.relative_breakage`, the run's own);
- :func:`bilinear_yield`: the yield stress of a compression curve, where the two straight
  lines that fit it best in the e–log σ plane meet (an objective stand-in for
  Casagrande's construction);
- :func:`load_oedometer`: the ``oedometer`` table of a run (see
  :data:`idem_yade.experiments.loading.OEDOMETER_COLUMNS`).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "porosity",
    "void_ratio",
    "axial_strain",
    "inertial_number",
    "equivalent_diameters",
    "percentile_size",
    "bilinear_yield",
    "load_oedometer",
]


def _positive(name, value):
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


def porosity(solid_volume, area, height):
    """``1 - V_s / (A H)`` of a box sample (m³, m², m)."""
    return 1.0 - _positive("solid_volume", solid_volume) / (_positive("area", area) * _positive("height", height))


def void_ratio(solid_volume, area, height):
    """``e = (A H - V_s) / V_s``: volume of the voids per volume of solids.

    ``V_s`` is the volume of the solids, grains and fines (the fines of crushed grains stay
    in the sample: it is the initial solid volume when mass is conserved).
    """
    vs = _positive("solid_volume", solid_volume)
    return (_positive("area", area) * _positive("height", height) - vs) / vs


def axial_strain(height, initial_height):
    """``ε_a = (H0 - H) / H0``, compression positive."""
    h0 = _positive("initial_height", initial_height)
    return (h0 - float(height)) / h0


def inertial_number(strain_rate, diameter, density, stress):
    """The inertial number ``I = |ε̇| d √(ρ / σ)`` of a loading (MiDi 2004; da Cruz et al. 2005).

    Parameters
    ----------
    strain_rate : float
        Axial strain rate, 1/s (the top wall's speed over the sample height).
    diameter : float
        Mean grain diameter, m.
    density : float
        Grain density, kg/m³.
    stress : float
        Vertical stress, Pa; ``inf`` is returned where it is not positive (no confinement).

    Returns
    -------
    float
        ``I``; below about 1e-3 the loading is quasi-static.
    """
    s = float(stress)
    if not s > 0.0:
        return math.inf
    return abs(float(strain_rate)) * _positive("diameter", diameter) * math.sqrt(_positive("density", density) / s)


def equivalent_diameters(mass, density):
    """Volume-equivalent diameters ``(6 m / (π ρ))^(1/3)`` (m) of grains of masses ``mass`` (kg)."""
    m = np.asarray(mass, dtype=np.float64)
    return np.cbrt(6.0 * m / (math.pi * _positive("density", density)))


def percentile_size(diameters, masses, fraction, *, fines_mass=0.0):
    """Size below which ``fraction`` of the mass lies (d10, d50, d60 for 0.1, 0.5, 0.6), m.

    Read on the log-linear interpolation of the grading curve between the grains' sizes.
    """
    from .analysis import grading_curve

    d = np.unique(np.asarray(diameters, dtype=np.float64).reshape(-1))  # sorted, each size once
    if d.size == 0:
        return math.nan
    f = grading_curve(diameters, masses, d, fines_mass=fines_mass)
    q = float(fraction)
    if q <= f[0]:
        return float(d[0])
    if q >= f[-1]:
        return float(d[-1])
    return float(np.exp(np.interp(q, f, np.log(d))))


def bilinear_yield(stress, void_ratio, *, min_points=3):
    """Yield stress of a compression curve: the corner of the best two-line fit of ``e`` against ``log σ``.

    Every split of the points (sorted by stress, at least ``min_points`` on each side) is
    fitted by two straight lines in the plane ``(ln σ, e)``, each scaled by its range; the
    lines are total-least-squares fits (orthogonal distances: a branch at a constant
    stress, as a crushing pack's envelope, is a vertical line), and the split of smallest
    total squared distance wins. The yield stress is where its two lines cross (clipped to
    the points' range).

    Parameters
    ----------
    stress : (K,) float
        Vertical stresses, Pa (points with ``σ <= 0`` are left out).
    void_ratio : (K,) float

    Returns
    -------
    (float, float, float)
        ``(σ_y Pa, slope before, slope after)``, the slopes ``de / d ln σ`` (the
        compression index is ``-slope ln 10``; ``-inf`` for a vertical branch); NaNs when
        there are too few points.
    """
    s = np.asarray(stress, dtype=np.float64).reshape(-1)
    e = np.asarray(void_ratio, dtype=np.float64).reshape(-1)
    keep = (s > 0.0) & np.isfinite(s) & np.isfinite(e)
    x, y = np.log(s[keep]), e[keep]
    order = np.lexsort((-y, x))
    x, y = x[order], y[order]
    k = int(min_points)
    if x.size < 2 * k:
        return math.nan, math.nan, math.nan
    sx = max(float(np.ptp(x)), 1e-300)
    sy = max(float(np.ptp(y)), 1e-300)
    pts = np.column_stack([x / sx, y / sy])

    def line(q):
        c = q.mean(axis=0)
        _, sv, vt = np.linalg.svd(q - c, full_matrices=False)
        return c, vt[0], float(sv[1] ** 2) if sv.size > 1 else 0.0

    best = None
    for i in range(k, x.size - k + 1):
        l1, l2 = line(pts[:i]), line(pts[i:])
        err = l1[2] + l2[2]
        if best is None or err < best[0]:
            best = (err, l1, l2)
    (c1, d1, _), (c2, d2, _) = best[1], best[2]
    m = np.column_stack([d1, -d2])
    if abs(np.linalg.det(m)) < 1e-12:
        xc = 0.5 * (c1[0] + c2[0])
    else:
        t = np.linalg.solve(m, c2 - c1)
        xc = float(c1[0] + t[0] * d1[0])
    xc = float(np.clip(xc * sx, x[0], x[-1]))

    def slope(d):
        return float(d[1] * sy / (d[0] * sx)) if d[0] != 0.0 else -math.inf

    return math.exp(xc), slope(d1), slope(d2)


def load_oedometer(out_dir):
    """The ``oedometer`` table of a run as a dict of arrays, with its attributes.

    Returns ``(table, attrs)``: ``table`` maps the columns of
    :data:`idem_yade.experiments.loading.OEDOMETER_COLUMNS` to arrays (one row per series row);
    ``attrs`` holds ``grading_sizes`` (m), ``area`` (m²), ``initial_height`` (m),
    ``solid_volume`` (m³), ``stage_ends`` (row indices) and ``stage_labels``.
    Raises KeyError when the run has no ``oedometer`` table.
    """
    from .analysis import _open, _read_table

    with _open(out_dir) as f:
        if "oedometer" not in f:
            raise KeyError(f"{out_dir} has no oedometer table (is it an oedometer run?)")
        table = _read_table(f["oedometer"])
        attrs = {k[len("oedometer_"):]: f.attrs[k] for k in f.attrs if k.startswith("oedometer_")}
    if "stage_labels" in attrs:
        attrs["stage_labels"] = [str(v) for v in attrs["stage_labels"]]
    return table, attrs
