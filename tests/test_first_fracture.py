"""The first fracture caught when it happens, from a grain at rest (issue 28).

- the contact kernel's per-body first moment of the node forces and its criterion ratio
  (σ_T/σ_B, σ_v/σ_B) equal what :func:`~idem_yade.breakage.breaker.check_criterion`
  computes from the node forces, to round-off; the Jacobi spread equals numpy's
  eigenvalues, degenerate (two-point load) tensors included;
- a grain breaks at the step at which its ratio first passes 1, whatever the check
  interval (1000 or 25 steps) and the time-step cap (1 or 2 ns);
- the set-ups start the grains at rest, touching: both plates carry load from the first
  rows on, and the top plate's force never drops to zero before the first fracture.

Small grains (10–12 voxels) so that each run takes a few seconds.
"""

import math

import numpy as np
import pytest

from idem_yade.breakage import breaker as bk
from idem_yade.breakage import stress as st
from idem_yade.experiments.setups import SingleSphereSetup, ThreeParticleSetup
from idem_yade.hosts.standalone import StandaloneHost
from idem_yade.mechanics._contact_kernel import CRIT_TRESCA, CRIT_VON_MISES, _principal_spread, criterion_ratios
from idem_yade.runner import Simulation, breakage_config

STRENGTH = 45e6  # Pa


# ---------------------------------------------------------------------------------------
# the invariants against the reference
# ---------------------------------------------------------------------------------------


def test_principal_spread_is_numpys_eigenvalues():
    """``σ_max − σ_min`` by Jacobi equals ``numpy.linalg.eigvalsh``'s to 1e-13 of the tensor's size,
    on random tensors and on uniaxial ones (two equal eigenvalues, where a closed form loses digits)."""
    rng = np.random.default_rng(3)
    tensors = [0.5 * (a + a.T) for a in rng.normal(size=(200, 3, 3))]
    for _ in range(50):  # uniaxial along a random axis, plus a hydrostatic part
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        tensors.append(rng.normal() * np.outer(n, n) + rng.normal() * np.eye(3))
    tensors.append(np.zeros((3, 3)))
    for t in tensors:
        e = np.linalg.eigvalsh(t)
        got = _principal_spread(t[0, 0], t[1, 1], t[2, 2], t[0, 1], t[0, 2], t[1, 2])
        assert got == pytest.approx(e[2] - e[0], abs=1e-13 * max(np.abs(t).sum(), 1e-300))


def _loaded_three_particles(steps=600):
    setup = ThreeParticleSetup(grain_voxels=10, strength=STRENGTH)
    host = StandaloneHost(setup.build())
    host.advance(steps, want_details=False)
    return host


def test_kernel_ratio_is_check_criterion():
    """On three loaded grains (grain–grain and grain–wall contacts): each body's first moment over its volume
    is Eq. 10's stress from its node forces, and the kernel's σ_T/σ_B and σ_v/σ_B are check_criterion's, to 1e-12."""
    host = _loaded_three_particles()
    eng = host.engine
    model = eng.model
    model.watch({i: STRENGTH for i in model.ids.tolist()})  # (the kernel sums the moments only for a watch)
    pos, quat = eng.pos.copy(), eng.quat.copy()
    res = model.compute(eng.ids, pos, quat, eng.vel.copy(), eng.angvel.copy(), eng.wall_pos.copy(),
                        eng.wall_vel.copy(), eng.dt, want_details=True)
    moments = model.stress_moments()
    tresca = model.criterion_ratios(STRENGTH, "both")
    mises = model.criterion_ratios(STRENGTH, "von_mises")
    assert tresca.shape == (3,)
    n_loaded = 0
    for row, i in enumerate(model.ids.tolist()):
        nodes = res.node_forces(i)
        particle = model.particle(i)
        ref = st.stress_tensor(nodes.point, nodes.force, pos[row], particle.volume)
        got = moments[row]
        scale = np.abs(ref).max()
        n_loaded += scale > 0.0
        np.testing.assert_allclose(got / particle.volume, ref[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]], rtol=0,
                                   atol=1e-12 * scale)
        check = bk.check_criterion(particle, pos=pos[row], points=nodes.point, forces=nodes.force, strength=STRENGTH)
        assert tresca[row] == pytest.approx(check.stresses.tresca / STRENGTH, rel=1e-12, abs=1e-300)
        assert mises[row] == pytest.approx(check.stresses.von_mises / STRENGTH, rel=1e-12, abs=1e-300)
    assert n_loaded == 3  # every grain carries load (on each other and on the plates)


def test_the_watch_changes_no_force_and_its_moments_are_summed_only_when_on():
    """The same step with the watch off and on gives bit-identical forces, torques and wall forces (the watch
    only adds sums); without a watch the kernel sums no first moments (zeros), with one it does."""
    host = _loaded_three_particles()
    eng = host.engine
    model = eng.model
    state = (eng.ids, eng.pos.copy(), eng.quat.copy(), eng.vel.copy(), eng.angvel.copy(), eng.wall_pos.copy(),
             eng.wall_vel.copy(), eng.dt)
    history = model.get_state()
    out = {}
    for on in (False, True, False):
        model.set_state(history)
        model.watch({i: STRENGTH for i in model.ids.tolist()} if on else None)
        res = model.compute(*state)
        out.setdefault(on, []).append((res.force.copy(), res.torque.copy(), res.wall_force.copy(),
                                       model.stress_moments()))
    for (f0, t0, w0, m0), (f1, t1, w1, m1) in [(out[False][0], out[True][0]), (out[False][1], out[True][0])]:
        assert np.array_equal(f0, f1) and np.array_equal(t0, t1) and np.array_equal(w0, w1)
        assert np.all(m0 == 0.0) and np.all(np.abs(m1).max(axis=1) > 0.0)


def test_watched_ratio_is_the_largest_and_the_numba_reference():
    """The watch gives the largest ratio of the watched bodies and whose it is; a body with an infinite
    strength is not watched; :func:`criterion_ratios` on the moments agrees."""
    host = _loaded_three_particles()
    model = host.model
    ids = model.ids.tolist()
    strengths = {ids[0]: STRENGTH, ids[1]: 2 * STRENGTH, ids[2]: math.inf}
    host.advance(1, want_details=False, strengths=strengths)
    ratio, body = model.watched()
    s = np.array([STRENGTH, 2 * STRENGTH, 1.0])
    vol = np.array([model.particle(i).volume for i in ids])
    exact = criterion_ratios(np.ascontiguousarray(model.stress_moments()), vol, s, CRIT_TRESCA)
    k = int(np.argmax(exact[:2]))
    assert body == ids[k]
    # exact where it may reach 1, else a bound below (σ_T ≥ σ_v / 2)
    assert ratio <= exact[k] * (1 + 1e-12)
    v = criterion_ratios(np.ascontiguousarray(model.stress_moments()), vol, s, CRIT_VON_MISES)
    assert ratio >= 0.5 * v[k] * (1 - 1e-12)
    with pytest.raises(ValueError, match="criterion"):
        model.watch(strengths, "mohr")
    with pytest.raises(ValueError, match="strength of body"):
        model.watch({ids[0]: -1.0})


# ---------------------------------------------------------------------------------------
# the breaking step is the crossing step
# ---------------------------------------------------------------------------------------


def _first_fracture(*, check_every, dt=1e-9, voxels=12, watch=True):
    """(event, load N, host) of the first fracture of a sphere between plates at 2 m/s."""
    setup = SingleSphereSetup(grain_voxels=voxels, strength=STRENGTH, dt=dt)
    host = StandaloneHost(setup.build())
    sim = Simulation(host, 10**9, config=breakage_config(setup), check_every=check_every, output_every=10**9,
                     watch_criterion=watch)
    seen = {}
    check = sim.check_breakage

    def check_and_read():
        ids, pos, normal, vel, force = host.wall_state()
        events = check()
        if events and not seen:
            seen["load"] = 0.5 * float(sum(-force[k] @ normal[k] for k in range(2)))
        return events

    sim.check_breakage = check_and_read
    while not sim.events and host.step < 100_000:
        sim.run_for(1000)
    assert sim.events, "the sphere did not break"
    return sim.events[0], seen["load"], setup


def _own_strength(setup):
    """σ_B of the set-up's sphere at its own size (size hardening: STRENGTH at d_0, a little off it)."""
    (body,) = setup.build().bodies.values()
    return float(body.meta["strength"])


def _ratio_after(setup, n_steps):
    """σ_T/σ_B of the sphere after ``n_steps`` steps of a fresh run, from the forces of the last step."""
    host = StandaloneHost(setup.build())
    host.advance(n_steps, want_details=False)
    return float(host.model.criterion_ratios(_own_strength(setup), "both")[0])


def test_breaking_step_is_the_crossing_step():
    """Checked every 1000 or every 25 steps, the sphere breaks at the same step, the first at which σ_T/σ_B
    reaches 1 (below 1 at the step before, in a fresh run of the same steps), and σ_T/σ_B there is within
    3 % of 1; without the watch, checks every 1000 steps break it later and higher."""
    ev, load, setup = _first_fracture(check_every=1000)
    ev25, load25, _ = _first_fracture(check_every=25)
    assert ev.step == ev25.step
    assert load25 == pytest.approx(load, rel=0.03)
    assert 1.0 <= ev.sigma_T / _own_strength(setup) <= 1.03
    assert _ratio_after(setup, ev.step - 1) < 1.0 <= _ratio_after(setup, ev.step)
    late, late_load, _ = _first_fracture(check_every=1000, watch=False)
    assert late.step > ev.step and late.sigma_T > ev.sigma_T


def test_first_fracture_force_does_not_depend_on_the_time_step():
    """With the time step capped at 1 ns and at 2 ns, the first-fracture load is the same within 3 %."""
    _, load1, _ = _first_fracture(check_every=200, dt=1e-9)
    _, load2, _ = _first_fracture(check_every=200, dt=2e-9)
    assert load2 == pytest.approx(load1, rel=0.03)


# ---------------------------------------------------------------------------------------
# from rest
# ---------------------------------------------------------------------------------------


def _plate_forces_to_first_fracture(setup, every=20):
    """(step, top, bottom) plate forces (N) every ``every`` steps up to the first fracture."""
    host = StandaloneHost(setup.build())
    sim = Simulation(host, 10**9, config=breakage_config(setup), check_every=200, output_every=10**9)
    rows = []
    ids = list(host.wall_state()[0])
    top, bottom = ids.index(host.top_wall), ids.index(host.bottom_wall)
    while not sim.events and host.step < 60_000:
        sim.run_for(every)
        if sim.events:
            break
        _, _, normal, _, force = host.wall_state()
        rows.append((host.step, float(-force[top] @ normal[top]), float(-force[bottom] @ normal[bottom])))
    assert sim.events, "no fracture"
    return np.array(rows), sim.events[0]


#: Rows (every 20 steps, 40 nm of travel at 2 m/s) over which both plates must carry load: to the first
#: fracture for the sphere; for the three grains, over the first 6 µm of travel (the loading up to about
#: 25 N), after which the stack of three point contacts rearranges (at 10 voxels its grains slide apart
#: between about 9 and 36 µm of travel, both plates unloaded: the stack's own instability, not a strike
#: on a grain left free at the start).
LOADED_ROWS = {"single_sphere": None, "three_particle": 150}


@pytest.mark.parametrize("setup", [SingleSphereSetup(grain_voxels=10, strength=STRENGTH),
                                   ThreeParticleSetup(grain_voxels=10, strength=STRENGTH)],
                         ids=["sphere", "three-particle"])
def test_grains_start_at_rest_and_the_top_plate_never_strikes_a_free_grain(setup):
    """The grains start touching (no node inside anything, the top plate on the highest node) and, at 2 m/s,
    both plates carry load from the second row (40 steps, 80 nm of travel) on: the top plate's force never
    drops to zero (it would, were a grain free), to the first fracture (the sphere) or over the first 6 µm
    of travel (the three grains, :data:`LOADED_ROWS`)."""
    scene = setup.build()
    host = StandaloneHost(scene)  # refuses overlaps deeper than a hundredth of a voxel
    views = host.bodies()
    ids, pos, normal, *_ = host.wall_state()
    from idem_yade.particles.frames import quat_to_matrix

    nodes = np.concatenate([v.pos + v.particle.nodes @ quat_to_matrix(v.quat).T for v in views])
    k_top, k_bottom = list(ids).index(host.top_wall), list(ids).index(host.bottom_wall)
    h = views[0].particle.voxel_size
    assert nodes[:, 2].max() == pytest.approx(pos[k_top, 2], abs=1e-9 * h)
    assert nodes[:, 2].min() == pytest.approx(pos[k_bottom, 2], abs=1e-9 * h)
    rows, ev = _plate_forces_to_first_fracture(setup)
    assert len(rows) >= 5
    loaded = rows[1:LOADED_ROWS[setup.name]]
    assert np.all(loaded[:, 1] > 0.0), loaded[loaded[:, 1] <= 0.0][:3]
    assert np.all(loaded[:, 2] > 0.0), loaded[loaded[:, 2] <= 0.0][:3]
