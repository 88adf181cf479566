"""Particle stress (Eq. 10), Tresca (Eq. 11), von Mises (Eq. 12), criterion and Weibull (Eq. 16)."""

import math

import numpy as np
import pytest
from scipy import stats

from idem_yade.particles import grains
from idem_yade.particles.particle import ImageParticle
from idem_yade.breakage.stress import (
    CRITERIA,
    StressState,
    criterion_met,
    principal_stresses,
    sample_weibull_strength,
    size_effect_strength,
    stress_state,
    stress_tensor,
    tresca,
    von_mises,
)


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def test_sphere_squeezed_at_poles_gives_closed_form():
    R, F = 0.375e-3, 12.0
    V = 4.0 / 3.0 * math.pi * R**3
    c = np.array([1.0, -2.0, 0.5]) * 1e-3
    points = c + np.array([[0.0, 0.0, R], [0.0, 0.0, -R]])
    forces = np.array([[0.0, 0.0, -F], [0.0, 0.0, F]])  # on the particle, pushing in
    s = stress_tensor(points, forces, c, V)
    assert s[2, 2] == pytest.approx(-2.0 * F * R / V, rel=1e-12)
    assert s[2, 2] == pytest.approx(-3.0 * F / (2.0 * math.pi * R**2), rel=1e-12)
    off = s.copy()
    off[2, 2] = 0.0
    assert np.abs(off).max() <= 1e-12 * abs(s[2, 2])
    st = stress_state(points, forces, c, V)
    np.testing.assert_allclose(st.principal, [0.0, 0.0, s[2, 2]], atol=1e-9 * abs(s[2, 2]))
    assert st.tresca == pytest.approx(0.5 * abs(s[2, 2]), rel=1e-12)
    assert st.von_mises == pytest.approx(abs(s[2, 2]), rel=1e-12)


def test_voxel_sphere_volume_gives_closed_form_within_one_percent():
    d = 40
    h = 1e-5
    p = ImageParticle.from_mask(grains.sphere(d), h, density=2650.0)
    R, F = 0.5 * d * h, 3.0
    points = np.array([[0.0, 0.0, R], [0.0, 0.0, -R]])
    forces = np.array([[0.0, 0.0, -F], [0.0, 0.0, F]])
    s = stress_tensor(points, forces, np.zeros(3), p.volume)
    assert s[2, 2] == pytest.approx(-3.0 * F / (2.0 * math.pi * R**2), rel=0.01)


def test_pulling_is_tension_positive_and_tensor_is_symmetrised():
    c = np.zeros(3)
    points = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    pull = np.array([[2.0, 0.0, 0.0], [-2.0, 0.0, 0.0]])
    assert stress_tensor(points, pull, c, 1.0)[0, 0] == pytest.approx(4.0)
    # a force couple f ⊗ r that is not symmetric on its own
    points = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    shear = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    s = stress_tensor(points, shear, c, 2.0)
    np.testing.assert_allclose(s, s.T, atol=0)
    assert s[0, 1] == pytest.approx(0.5)  # ½ (Σ f_y r_x) / V = ½ · 2 / 2


def test_tresca_and_von_mises_equal_closed_forms_for_random_tensors():
    rng = np.random.default_rng(7)
    for _ in range(20):
        a = rng.normal(scale=50e6, size=(3, 3))
        s = 0.5 * (a + a.T)
        p = principal_stresses(s)
        assert np.all(np.diff(p) <= 0.0)
        np.testing.assert_allclose(np.sort(p), np.linalg.eigvalsh(s), rtol=0, atol=1e-6)
        vm_components = math.sqrt(
            0.5 * ((s[0, 0] - s[1, 1]) ** 2 + (s[1, 1] - s[2, 2]) ** 2 + (s[2, 2] - s[0, 0]) ** 2)
            + 3.0 * (s[0, 1] ** 2 + s[1, 2] ** 2 + s[0, 2] ** 2)
        )
        assert von_mises(p) == pytest.approx(vm_components, rel=1e-10)
        shears = [abs(p[i] - p[j]) / 2 for i in range(3) for j in range(3)]
        assert tresca(p) == pytest.approx(max(shears), rel=1e-12)


def test_invariants_do_not_depend_on_the_frame():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(6, 3))
    forces = rng.normal(size=(6, 3))
    c = points.mean(axis=0)
    a = stress_state(points, forces, c, 2.5)
    q = _random_rotation(rng)
    b = stress_state(points @ q.T, forces @ q.T, c @ q.T, 2.5)
    np.testing.assert_allclose(b.tensor, q @ a.tensor @ q.T, atol=1e-12)
    np.testing.assert_allclose(b.principal, a.principal, atol=1e-12)
    assert b.tresca == pytest.approx(a.tresca, rel=1e-12)
    assert b.von_mises == pytest.approx(a.von_mises, rel=1e-12)


def test_criteria():
    def state(t, v):
        return StressState(tensor=np.zeros((3, 3)), principal=np.zeros(3), tresca=t, von_mises=v)

    sb = 100e6
    table = {  # (σ_T > σ_B, σ_v > σ_B) → expected per criterion
        (False, False): dict(both=False, tresca=False, von_mises=False, either=False),
        (True, False): dict(both=False, tresca=True, von_mises=False, either=True),
        (False, True): dict(both=False, tresca=False, von_mises=True, either=True),
        (True, True): dict(both=True, tresca=True, von_mises=True, either=True),
    }
    for (t, v), want in table.items():
        st = state(2 * sb if t else 0.5 * sb, 2 * sb if v else 0.5 * sb)
        for crit in CRITERIA:
            assert criterion_met(st, sb, crit) is want[crit], (t, v, crit)
    assert criterion_met(state(sb, sb), sb, "either") is False  # strictly greater
    with pytest.raises(ValueError, match="criterion must be one of"):
        criterion_met(state(1, 1), sb, "rankine")
    with pytest.raises(ValueError, match="strength"):
        criterion_met(state(1, 1), -1.0)


def test_weibull_size_effect_halving_diameter_doubles_strength_for_m3():
    assert size_effect_strength(100e6, 0.375e-3, 0.75e-3, 3.0) == pytest.approx(200e6, rel=1e-12)
    out = size_effect_strength(45e6, np.array([0.75, 0.375, 0.1875]), 0.75, 3.0)
    np.testing.assert_allclose(out, [45e6, 90e6, 180e6], rtol=1e-12)
    # general m: σ ∝ d^(-3/m)
    assert size_effect_strength(1.0, 0.5, 1.0, 6.0) == pytest.approx(2.0**0.5, rel=1e-12)
    with pytest.raises(ValueError, match="Weibull modulus"):
        size_effect_strength(1.0, 0.5, 1.0, 0.0)


def test_random_weibull_strength_is_seeded_and_weibull_distributed():
    a = sample_weibull_strength(100e6, 3.0, 20000, seed=11)
    b = sample_weibull_strength(100e6, 3.0, 20000, seed=11)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, sample_weibull_strength(100e6, 3.0, 20000, seed=12))
    ks = stats.kstest(a, stats.weibull_min(3.0, scale=100e6).cdf)
    assert ks.pvalue > 1e-3
    # mean = scale Γ(1 + 1/m); the sample mean's standard error is 0.36 % here
    assert a.mean() == pytest.approx(100e6 * math.gamma(1 + 1 / 3), rel=0.015)
    assert isinstance(sample_weibull_strength(1.0, 3.0, seed=1), float)


def test_input_errors_name_the_problem():
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        stress_tensor(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="forces must have the shape"):
        stress_tensor(np.zeros((3, 3)), np.zeros((2, 3)), np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="volume"):
        stress_tensor(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="finite"):
        stress_tensor(np.full((1, 3), np.nan), np.zeros((1, 3)), np.zeros(3), 1.0)
    assert np.all(stress_tensor(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(3), 1.0) == 0.0)
