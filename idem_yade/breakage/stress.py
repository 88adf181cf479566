"""Particle stress from contact forces, its invariants, the breakage criterion and the Weibull size effect (paper §2.2, Eqs. 10–12, 16).

Contract: every function here takes plain numpy arrays in SI units (N, m, Pa) in one
frame of the caller's choice (the stress tensor comes out in that frame) and returns
plain numbers, arrays or a frozen :class:`StressState`. **Tension is positive.**
Nothing here knows about voxels, particles or engines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "CRITERIA",
    "StressState",
    "stress_tensor",
    "principal_stresses",
    "tresca",
    "von_mises",
    "stress_state",
    "criterion_met",
    "size_effect_strength",
    "sample_weibull_strength",
    "grain_strengths",
    "check_reference_diameter",
]

#: Names accepted by :func:`criterion_met`. ``"both"`` is the paper's rule (Algorithm 1);
#: it is the Tresca condition (see :func:`criterion_met`).
CRITERIA = ("both", "tresca", "von_mises", "either")


@dataclass(frozen=True)
class StressState:
    """Stress of one particle (Pa, tension positive).

    Attributes
    ----------
    tensor : (3, 3) float64
        Symmetric Cauchy stress averaged over the particle (Eq. 10), in the frame of
        the points and forces it was computed from.
    principal : (3,) float64
        Principal stresses, descending (``principal[0]`` is the most tensile).
    tresca : float
        ``½ max |σ_a − σ_b|`` (Eq. 11), the maximum shear stress.
    von_mises : float
        Equivalent stress of Eq. 12.
    """

    tensor: np.ndarray
    principal: np.ndarray
    tresca: float
    von_mises: float


def _points_forces(points, forces):
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(forces, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    if f.shape != p.shape:
        raise ValueError(f"forces must have the shape of points {p.shape}, got {f.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(f))):
        raise ValueError("points and forces must be finite")
    return p, f


def stress_tensor(points, forces, centroid, volume):
    """Average stress of a particle from the forces acting on it (Eq. 10).

    ``σ = (1/V) Σ_n sym(f_n ⊗ (p_n − c))`` with ``sym(A) = (A + Aᵀ)/2``. With the
    forces *on* the particle this is tension-positive: two forces squeezing a sphere of
    radius R at its poles give ``σ_zz = −2FR/V``.

    Parameters
    ----------
    points : (N, 3) float
        Points of application, m.
    forces : (N, 3) float
        Force on the particle at each point, N.
    centroid : (3,) float
        The particle's centroid, m, same frame.
    volume : float
        The particle's volume, m³ (the paper writes it as m/ρ).

    Returns
    -------
    (3, 3) float64
        Symmetric stress tensor, Pa. N = 0 gives zeros.
    """
    p, f = _points_forces(points, forces)
    c = np.asarray(centroid, dtype=np.float64).reshape(3)
    v = float(volume)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"volume must be finite and positive, got {volume!r}")
    a = f.T @ (p - c) / v
    return 0.5 * (a + a.T)


def principal_stresses(tensor):
    """(3,) eigenvalues of a symmetric stress tensor, descending (Pa)."""
    s = np.asarray(tensor, dtype=np.float64)
    if s.shape != (3, 3):
        raise ValueError(f"stress tensor must be 3×3, got shape {s.shape}")
    return np.linalg.eigvalsh(0.5 * (s + s.T))[::-1].copy()


def tresca(principal):
    """Tresca stress ``½ max_{a,b} |σ_a − σ_b|`` of three principal stresses (Eq. 11), Pa."""
    p = np.asarray(principal, dtype=np.float64).reshape(3)
    return 0.5 * float(p.max() - p.min())


def von_mises(principal):
    """Von Mises stress ``sqrt(½[(σ1−σ2)² + (σ2−σ3)² + (σ3−σ1)²])`` (Eq. 12), Pa."""
    s1, s2, s3 = np.asarray(principal, dtype=np.float64).reshape(3)
    return math.sqrt(0.5 * ((s1 - s2) ** 2 + (s2 - s3) ** 2 + (s3 - s1) ** 2))


def stress_state(points, forces, centroid, volume):
    """Stress tensor (Eq. 10), principal stresses, Tresca (Eq. 11) and von Mises (Eq. 12)."""
    t = stress_tensor(points, forces, centroid, volume)
    p = principal_stresses(t)
    return StressState(tensor=t, principal=p, tresca=tresca(p), von_mises=von_mises(p))


def criterion_met(state, strength, criterion="both"):
    """Whether a particle may break (Algorithm 1).

    Parameters
    ----------
    state : StressState
    strength : float
        σ_B, Pa, > 0.
    criterion : {"both", "tresca", "von_mises", "either"}
        ``"both"`` (the paper's rule): σ_v > σ_B **and** σ_T > σ_B; ``"tresca"``:
        σ_T > σ_B; ``"von_mises"``: σ_v > σ_B; ``"either"``: one of them.

    Notes
    -----
    With σ_T the maximum shear stress ``½ max |σ_a − σ_b|`` (Eq. 11) and σ_v of Eq. 12,
    ``√3 σ_T ≤ σ_v ≤ 2 σ_T`` for every stress state (pure shear gives √3, uniaxial stress
    2). So σ_v > σ_T always, and the paper's "von Mises and Tresca" rule is the Tresca
    condition alone: ``"both"`` and ``"tresca"`` decide alike, and ``"either"`` is the
    von Mises condition. Under a two-point load (uniaxial, σ_T = σ/2) a grain breaks
    when its axial stress exceeds 2 σ_B.
    """
    s = float(strength)
    if not math.isfinite(s) or s <= 0.0:
        raise ValueError(f"strength must be finite and positive (Pa), got {strength!r}")
    t = state.tresca > s
    v = state.von_mises > s
    if criterion == "both":
        return bool(t and v)
    if criterion == "tresca":
        return bool(t)
    if criterion == "von_mises":
        return bool(v)
    if criterion == "either":
        return bool(t or v)
    raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")


def size_effect_strength(strength, diameter, parent_diameter, m):
    """Weibull size effect of strength (Eq. 16): ``σ_sub = σ_main (d_sub / d_main)^(−3/m)``.

    Parameters
    ----------
    strength : float
        σ_B of the parent, Pa.
    diameter, parent_diameter : float or array
        Volume-equivalent diameters of the sub-grain(s) and of the parent, m.
    m : float
        Weibull modulus, > 0.

    Returns
    -------
    float or ndarray
        Strength of the sub-grain(s), Pa (m = 3: halving d doubles σ).
    """
    m = float(m)
    if not math.isfinite(m) or m <= 0.0:
        raise ValueError(f"Weibull modulus m must be finite and positive, got {m!r}")
    d = np.asarray(diameter, dtype=np.float64)
    d0 = float(parent_diameter)
    if d0 <= 0.0 or np.any(d <= 0.0):
        raise ValueError("diameters must be positive")
    out = float(strength) * (d / d0) ** (-3.0 / m)
    return float(out) if out.ndim == 0 else out


def sample_weibull_strength(scale, m, size=None, *, seed=None, diameter=None, reference_diameter=None):
    """Random strengths from a Weibull distribution, with the size effect (McDowell & Bolton 1998).

    Without ``diameter``: ``P(σ_B ≤ s) = 1 − exp(−(s/scale)^m)``; the characteristic
    strength ``scale`` is the 63rd percentile (37 % survive it); the mean is
    ``scale · Γ(1 + 1/m)``.

    With ``diameter`` d and ``reference_diameter`` d_0 the survival probability of a
    grain of size d under σ is ``exp[−(d/d_0)³ (σ/scale)^m]`` (weakest link over the
    volume): a Weibull of the same modulus and the scale ``scale (d/d_0)^(−3/m)``
    (:func:`size_effect_strength`), so a grain twice d_0 is 2^(3/m) weaker at every
    percentile.

    Parameters
    ----------
    scale : float
        Characteristic strength σ_0 at ``reference_diameter``, Pa.
    m : float
        Weibull modulus (shape), > 0.
    size : int or tuple or None
        Output shape; None gives a float (with ``diameter``: its shape, or ``size``).
    seed : int, numpy.random.Generator or None
        Seed of ``numpy.random.default_rng`` (the same seed gives the same strengths).
    diameter : float or array or None
        Volume-equivalent diameters d of the grains, m (broadcast against ``size``).
    reference_diameter : float or None
        d_0, m, > 0; needed with ``diameter``.
    """
    scale = float(scale)
    m = float(m)
    if not (math.isfinite(scale) and scale > 0.0):
        raise ValueError(f"scale must be finite and positive (Pa), got {scale!r}")
    if not (math.isfinite(m) and m > 0.0):
        raise ValueError(f"Weibull modulus m must be finite and positive, got {m!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if diameter is not None:
        d0 = check_reference_diameter(reference_diameter)
        sc = np.asarray(size_effect_strength(scale, diameter, d0, m), dtype=np.float64)
        shape = sc.shape if size is None else size
        out = sc * rng.weibull(m, size=shape)
        return float(out) if np.ndim(out) == 0 else out
    out = scale * rng.weibull(m, size=size)
    return float(out) if size is None else out


def check_reference_diameter(value):
    """d_0 as a float, m; ValueError naming the value unless it is a finite length > 0."""
    try:
        d0 = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"reference_diameter d_0 must be a length > 0 m, got {value!r}") from None
    if isinstance(value, bool) or not (math.isfinite(d0) and d0 > 0.0):
        raise ValueError(f"reference_diameter d_0 must be a finite length > 0 m, got {value!r}")
    return d0


def grain_strengths(strength, m, diameters, *, reference_diameter, random=False, seed=None):
    """σ_B of grains of volume-equivalent ``diameters`` (m), size-hardened for every grain (docs/design.md §5).

    ``σ_B(d) = σ_0 (d/d_0)^(−3/m)`` (the law of Eq. 16 taken relative to d_0 instead of the
    parent); with ``random`` the draws have the survival probability
    ``exp[−(d/d_0)³ (σ/σ_0)^m]`` (:func:`sample_weibull_strength`), of which σ_B(d) is the
    37th percentile from the top (the characteristic strength).

    Parameters
    ----------
    strength : float
        σ_0, the characteristic strength of a grain of diameter d_0, Pa.
    m : float
        Weibull modulus, > 0.
    diameters : (n,) float
        Volume-equivalent diameters, m, > 0.
    reference_diameter : float
        d_0, m, > 0 (refused with its value otherwise).
    random : bool
        Draw (True) or take the characteristic strength (False).
    seed : int, numpy.random.Generator or None
        Seed of the draws.

    Returns
    -------
    (n,) float64
        Pa.
    """
    d0 = check_reference_diameter(reference_diameter)
    d = np.atleast_1d(np.asarray(diameters, dtype=np.float64))
    if d.ndim != 1 or not np.all(np.isfinite(d)) or np.any(d <= 0.0):
        raise ValueError(f"diameters must be finite lengths > 0 m, got {np.asarray(diameters).tolist()!r}")
    if random:
        return np.asarray(sample_weibull_strength(strength, m, d.shape, seed=seed, diameter=d,
                                                  reference_diameter=d0), dtype=np.float64)
    return np.asarray(size_effect_strength(strength, d, d0, m), dtype=np.float64).reshape(d.shape)
