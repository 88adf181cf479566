"""Size hardening of every grain's strength (docs/design.md §5): σ_B(d) = σ_0 (d/d_0)^(−3/m),
and Weibull draws of survival probability exp[−(d/d_0)³ (σ/σ_0)^m]."""

import math

import numpy as np
import pytest
from scipy import stats

from idem_yade.breakage.stress import grain_strengths, sample_weibull_strength, size_effect_strength
from idem_yade.experiments.oedometer import OedometerSetup
from idem_yade.experiments.setups import SingleSphereSetup, ThreeParticleSetup


def test_characteristic_strength_follows_the_size_law_exactly():
    d = np.array([0.5e-3, 1e-3, 2e-3])
    for m in (3.0, 6.0):
        s = grain_strengths(100e6, m, d, reference_diameter=1e-3)
        np.testing.assert_allclose(s, 100e6 * (d / 1e-3) ** (-3.0 / m), rtol=1e-14)
        slope = np.polyfit(np.log(d), np.log(s), 1)[0]
        assert slope == pytest.approx(-3.0 / m, abs=1e-12)
    # the same law as Eq. 16 (fragments relative to their parent)
    assert grain_strengths(45e6, 3.0, [0.375e-3], reference_diameter=0.75e-3)[0] == pytest.approx(
        size_effect_strength(45e6, 0.375e-3, 0.75e-3, 3.0), rel=1e-15)


@pytest.mark.parametrize("d", [0.5e-3, 2e-3])
def test_random_draws_have_the_weakest_link_survival(d):
    """20,000 draws against the survival exp[−(d/d_0)³ (σ/σ_0)^m] (Kolmogorov–Smirnov, p > 1e-3)."""
    m, s0, d0 = 3.0, 100e6, 1e-3
    draws = grain_strengths(s0, m, np.full(20000, d), reference_diameter=d0, random=True, seed=7)

    def cdf(s):
        return 1.0 - np.exp(-((d / d0) ** 3) * (s / s0) ** m)

    assert stats.kstest(draws, cdf).pvalue > 1e-3
    # 37 % survive the characteristic strength of size d (binomial: 4 standard deviations)
    sc = s0 * (d / d0) ** (-3.0 / m)
    p = math.exp(-1.0)
    assert abs(np.mean(draws > sc) - p) < 4.0 * math.sqrt(p * (1 - p) / draws.size)


def test_draws_are_seeded_and_scale_with_size_at_every_percentile():
    a = sample_weibull_strength(1.0, 3.0, seed=3, diameter=np.array([1.0, 2.0]), reference_diameter=1.0)
    b = sample_weibull_strength(1.0, 3.0, seed=3, diameter=np.array([1.0, 1.0]), reference_diameter=1.0)
    # the same uniform draws: the 2-d grain is exactly 2^(3/m) = 2 weaker
    assert a[0] == b[0] and a[1] == pytest.approx(0.5 * b[1], rel=1e-14)


@pytest.mark.parametrize("bad", [0.0, -1e-3, float("nan"), float("inf"), "x", True])
def test_non_positive_reference_diameter_is_refused_with_its_value(bad):
    with pytest.raises(ValueError, match="reference_diameter"):
        grain_strengths(1e6, 3.0, [1e-3], reference_diameter=bad)
    with pytest.raises(ValueError, match="reference_diameter"):
        SingleSphereSetup(reference_diameter=bad)
    if isinstance(bad, float) and bad <= 0:
        with pytest.raises(ValueError, match=repr(bad).replace("-", r"\-").replace(".", r"\.")):
            ThreeParticleSetup(reference_diameter=bad)


def test_each_set_up_documents_its_reference_diameter():
    assert SingleSphereSetup().d0 == 0.75e-3  # the paper's grain
    assert ThreeParticleSetup().d0 == 0.75e-3
    assert OedometerSetup(d50=0.6e-3).d0 == 0.6e-3  # a pack: its d50
    assert OedometerSetup(d50=0.6e-3, reference_diameter=1e-3).d0 == 1e-3  # the user's value
    assert SingleSphereSetup(reference_diameter=2e-3).d0 == 2e-3


def test_original_grains_get_their_size_hardened_strength():
    sp = SingleSphereSetup(diameter=1.5e-3, grain_voxels=16, strength=45e6)
    (b,) = sp.build().bodies.values()
    d = b.particle.equivalent_diameter
    assert b.meta["strength"] == pytest.approx(45e6 * (d / 0.75e-3) ** -1.0, rel=1e-13)
    assert b.meta["strength"] < 0.55 * 45e6  # about half: twice the reference size at m = 3
    tp = ThreeParticleSetup(grain_voxels=16, strength=45e6)
    scene = tp.build()
    for body in scene.bodies.values():
        de = body.particle.equivalent_diameter
        assert body.meta["strength"] == pytest.approx(45e6 * (de / 0.75e-3) ** -1.0, rel=1e-13)
    assert scene.material.reference_diameter == 0.75e-3
