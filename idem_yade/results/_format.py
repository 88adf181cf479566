"""Formatting of SI values and run parameters for figure titles (shared by the plots and the renderings).

Contract: pure functions from numbers and parameter dicts to strings (and unit scales);
no plotting here.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["caption", "num", "prefix"]

# parameter names accepted for the caption, first match wins
_ALIASES = {
    "sigma_B": ("sigma_B", "sigma_b", "strength", "sigmaB"),
    "kn": ("kn", "K", "K_n", "stiffness", "k_n"),
    "mu": ("mu", "friction", "friction_coefficient"),
    "dt": ("dt", "time_step", "timestep"),
    "loading_rate": ("loading_rate", "wall_velocity", "rate", "top_velocity"),
}


_PREFIXES = ((1e9, "G"), (1e6, "M"), (1e3, "k"), (1.0, ""), (1e-3, "m"), (1e-6, "µ"), (1e-9, "n"), (1e-12, "p"))


def prefix(values, unit, *, allowed=None):
    """Scale and label for ``values`` in ``unit`` so the largest magnitude is in [1, 1000)."""
    v = np.abs(np.asarray(values, dtype=np.float64))
    v = v[np.isfinite(v) & (v > 0)]
    top = float(v.max()) if v.size else 1.0
    choices = [p for p in _PREFIXES if allowed is None or p[1] in allowed]
    for scale, p in choices:
        if top >= scale * (1.0 - 1e-12):
            return 1.0 / scale, f"{p}{unit}"
    scale, p = choices[-1]
    return 1.0 / scale, f"{p}{unit}"


def num(value, unit):
    """'45 MPa', '7×10⁶ N/m', '1×10⁻⁹ s': a short human form of an SI value."""
    v = float(value)
    if unit in ("Pa",):
        f, u = prefix([v], unit)
        return f"{v * f:.3g} {u}"
    if v != 0.0 and (abs(v) >= 1e4 or abs(v) < 1e-2):
        e = int(math.floor(math.log10(abs(v))))
        m = v / 10**e
        sup = str(e).translate(str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹"))
        mant = f"{m:.3g}"
        body = f"10{sup}" if mant == "1" else f"{mant}×10{sup}"
        return f"{body} {unit}".strip()
    return f"{v:.3g} {unit}".strip()


def _param(params, key):
    for k in _ALIASES[key]:
        if k in params and isinstance(params[k], (int, float)) and not isinstance(params[k], bool):
            return float(params[k])
    return None


def caption(params):
    """One line stating a run's parameters: ``σ_B = 45 MPa, K = 7×10⁶ N/m, μ = 0.4, ...``."""
    parts = []
    for key, label, unit in (("sigma_B", "σ_B", "Pa"), ("kn", "K", "N/m"), ("mu", "μ", ""),
                             ("dt", "dt", "s"), ("loading_rate", "loading rate", "m/s")):
        v = _param(params, key)
        if v is not None:
            parts.append(f"{label} = {num(v, unit)}")
    name = params.get("name") or params.get("scene") or params.get("scenario")
    head = f"{name}: " if isinstance(name, str) else ""
    return head + (", ".join(parts) if parts else "parameters not recorded")
