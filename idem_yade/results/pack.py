"""What the crushable-sand community reads off an oedometer test of a pack (DESIGN.md §6).

Contract: pure functions over numpy arrays in SI units; nothing here runs a simulation.

- :func:`void_ratio` and :func:`porosity` of a box sample (solids volume, section, height);
- :func:`axial_strain`, :func:`inertial_number` (MiDi 2004; da Cruz et al. 2005:
  ``I = ε̇ d √(ρ / σ)``, quasi-static below about 1e-3);
- :func:`grading_curve`: the cumulative mass fraction finer than each size, from the
  grains' volume-equivalent diameters and masses (fines, below the smallest resolvable
  size, count as finer than every size);
- :func:`fractal_grading`: the ultimate grading of crushing, a fractal distribution of
  dimension ``D`` (≈ 2.5 for crushed sands: Turcotte 1986; Einav 2007);
- :func:`relative_breakage`: Einav's (2007) ``B_r`` — the area between the current and
  the initial grading over the area between the ultimate and the initial one, both on a
  logarithmic size axis — 0 for the initial grading, 1 for the ultimate;
- :func:`bilinear_yield`: the yield stress of a compression curve, where the two straight
  lines that fit it best in the e–log σ plane meet (an objective stand-in for
  Casagrande's construction);
- :func:`load_oedometer`: the ``oedometer`` table of a run (see
  :data:`idem_yade.loading.OEDOMETER_COLUMNS`).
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
    "grading_curve",
    "fractal_grading",
    "relative_breakage",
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


def grading_curve(diameters, masses, sizes, *, fines_mass=0.0):
    """Cumulative mass fraction of the sample finer than each size (the grading curve).

    Parameters
    ----------
    diameters : (G,) float
        Grains' volume-equivalent diameters, m (a sieve passes a grain of about that size).
    masses : (G,) float
        Their masses, kg.
    sizes : (S,) float
        Sizes at which to read the curve, m.
    fines_mass : float
        Mass of fines, kg, finer than every size.

    Returns
    -------
    (S,) float
        Fraction in [0, 1] of the total mass (grains + fines) in grains smaller than or
        equal to each size.
    """
    d = np.asarray(diameters, dtype=np.float64).reshape(-1)
    m = np.asarray(masses, dtype=np.float64).reshape(-1)
    if d.shape != m.shape:
        raise ValueError(f"diameters and masses differ in length: {d.size} and {m.size}")
    fines = float(fines_mass)
    if not (math.isfinite(fines) and fines >= 0.0):
        raise ValueError(f"fines_mass must be finite and >= 0, got {fines_mass!r}")
    total = float(m.sum()) + fines
    if not total > 0.0:
        raise ValueError("grading_curve needs some mass")
    order = np.argsort(d, kind="stable")
    cum = np.concatenate([[0.0], np.cumsum(m[order])])
    k = np.searchsorted(d[order], np.asarray(sizes, dtype=np.float64), side="right")
    return (cum[k] + fines) / total


def percentile_size(diameters, masses, fraction, *, fines_mass=0.0):
    """Size below which ``fraction`` of the mass lies (d10, d50, d60 for 0.1, 0.5, 0.6), m.

    Read on the log-linear interpolation of the grading curve between the grains' sizes.
    """
    d = np.sort(np.asarray(diameters, dtype=np.float64).reshape(-1))
    if d.size == 0:
        return math.nan
    f = grading_curve(diameters, masses, d, fines_mass=fines_mass)
    q = float(fraction)
    if q <= f[0]:
        return float(d[0])
    if q >= f[-1]:
        return float(d[-1])
    return float(np.exp(np.interp(q, f, np.log(d))))


def fractal_grading(sizes, d_max, d_min, *, dimension=2.5):
    """The fractal grading ``F(d) = (d^(3-D) - d_min^(3-D)) / (d_max^(3-D) - d_min^(3-D))`` (Einav 2007).

    The ultimate grading of crushing (Turcotte 1986: ``D ≈ 2.5`` for crushed rock and
    sands). 0 below ``d_min``, 1 above ``d_max``.
    """
    d = np.asarray(sizes, dtype=np.float64)
    a = 3.0 - float(dimension)
    hi, lo = _positive("d_max", d_max), _positive("d_min", d_min)
    if not lo < hi:
        raise ValueError(f"d_min must be < d_max, got {d_min!r} and {d_max!r}")
    if not 0.0 < a < 3.0:
        raise ValueError(f"dimension must be in (0, 3), got {dimension!r}")
    f = (np.clip(d, lo, hi) ** a - lo ** a) / (hi ** a - lo ** a)
    return f


def relative_breakage(current, initial, sizes, *, d_max=None, d_min=None, dimension=2.5):
    """Einav's (2007) relative breakage ``B_r``.

    ``B_r = ∫ (F − F0) d(ln d) / ∫ (F_u − F0) d(ln d)`` over ``[d_min, d_max]``: the area
    between the current grading ``F`` and the initial one ``F0`` over the area between the
    ultimate fractal grading ``F_u`` (:func:`fractal_grading`, dimension ``D``) and ``F0``,
    both on a logarithmic size axis.

    Parameters
    ----------
    current, initial : (S,) float
        Cumulative mass fractions finer than ``sizes`` (:func:`grading_curve`).
    sizes : (S,) float
        Increasing sizes, m (a fine logarithmic grid from ``d_min`` to ``d_max``).
    d_max, d_min : float or None
        Range of the ultimate grading, m; default the first and last of ``sizes``.
    dimension : float
        Fractal dimension of the ultimate grading (2.5).

    Returns
    -------
    float
        ``B_r``: 0 for the initial grading, 1 for the ultimate one.
    """
    d = np.asarray(sizes, dtype=np.float64).reshape(-1)
    f = np.asarray(current, dtype=np.float64).reshape(-1)
    f0 = np.asarray(initial, dtype=np.float64).reshape(-1)
    if not (d.shape == f.shape == f0.shape) or d.size < 2:
        raise ValueError(f"current, initial and sizes must have the same length >= 2, got {f.size}, {f0.size}, {d.size}")
    if np.any(np.diff(d) <= 0.0) or d[0] <= 0.0:
        raise ValueError("sizes must be positive and increasing")
    hi = d[-1] if d_max is None else float(d_max)
    lo = d[0] if d_min is None else float(d_min)
    fu = fractal_grading(d, hi, lo, dimension=dimension)
    x = np.log(d)
    potential = np.trapz(fu - f0, x)
    if not potential > 0.0:
        raise ValueError("the initial grading is not coarser than the ultimate one over these sizes: B_r is undefined")
    return float(np.trapz(f - f0, x) / potential)


def bilinear_yield(stress, void_ratio, *, min_points=3):
    """Yield stress of a compression curve: the corner of the best two-line fit of ``e`` against ``log σ``.

    Every split of the points (sorted by stress, at least ``min_points`` on each side) is
    fitted by two least-squares lines in ``(ln σ, e)``; the split of smallest total squared
    error wins and the yield stress is where its two lines cross (clipped to the points'
    range).

    Parameters
    ----------
    stress : (K,) float
        Vertical stresses, Pa (points with ``σ <= 0`` are left out).
    void_ratio : (K,) float

    Returns
    -------
    (float, float, float)
        ``(σ_y Pa, slope before, slope after)`` — the slopes are ``de / d ln σ`` (the
        compression index is ``-slope ln 10``); NaNs when there are too few points.
    """
    s = np.asarray(stress, dtype=np.float64).reshape(-1)
    e = np.asarray(void_ratio, dtype=np.float64).reshape(-1)
    keep = (s > 0.0) & np.isfinite(s) & np.isfinite(e)
    x, y = np.log(s[keep]), e[keep]
    order = np.argsort(x, kind="stable")
    x, y = x[order], y[order]
    k = int(min_points)
    if x.size < 2 * k:
        return math.nan, math.nan, math.nan
    best = None
    for i in range(k, x.size - k + 1):
        fits = [np.polyfit(x[:i], y[:i], 1), np.polyfit(x[i:], y[i:], 1)]
        err = sum(float(np.sum((np.polyval(f, xx) - yy) ** 2)) for f, xx, yy in ((fits[0], x[:i], y[:i]),
                                                                              (fits[1], x[i:], y[i:])))
        if best is None or err < best[0]:
            best = (err, fits)
    (a1, b1), (a2, b2) = best[1]
    xc = (b2 - b1) / (a1 - a2) if a1 != a2 else x[x.size // 2]
    xc = float(np.clip(xc, x[0], x[-1]))
    return math.exp(xc), float(a1), float(a2)


def load_oedometer(out_dir):
    """The ``oedometer`` table of a run as a dict of arrays, with its attributes.

    Returns ``(table, attrs)``: ``table`` maps the columns of
    :data:`idem_yade.loading.OEDOMETER_COLUMNS` to arrays (one row per series row);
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
