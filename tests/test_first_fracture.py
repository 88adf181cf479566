"""The first fracture caught when it happens, from a grain at rest (issue 28).

- the contact kernel's per-body first moment of the node forces and its criterion ratio
  (σ_T/σ_B, σ_v/σ_B) equal what :func:`~idem_yade.breakage.breaker.check_criterion`
  computes from the node forces, to round-off; the Jacobi spread equals numpy's
  eigenvalues, degenerate (two-point load) tensors included;
- a grain breaks at the step at which its ratio first passes 1, whatever the check
  interval (1000 or 25 steps) and the time-step cap (1 or 2 ns);
- the set-ups start the grains at rest: the single grain touching both plates, the three
  grains seated (unbalanced force ratio below 0.01); both plates carry load from the first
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
    setup = ThreeParticleSetup(grain_voxels=10, strength=STRENGTH, seating=False)  # (the kernel's sums, not the seating)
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
    # a watch that never stops the run (σ_B = inf), so that the kernel sums the first moments
    host.advance(n_steps, want_details=False, strengths={i: math.inf for i in host.model.ids.tolist()})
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


def _plate_forces_to_first_fracture(setup, scene, every=20):
    """(step, top, bottom) plate forces (N) every ``every`` steps of ``scene``'s loading up to the first fracture."""
    host = StandaloneHost(scene)  # refuses overlaps deeper than a hundredth of a voxel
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


def _nodes_and_plates(scene):
    from idem_yade.particles.frames import quat_to_matrix

    nodes = np.concatenate([b.pos + b.particle.nodes @ quat_to_matrix(b.quat).T for b in scene.bodies.values()])
    return (nodes, float(scene.walls[scene.top_wall].point[2]), float(scene.walls[scene.bottom_wall].point[2]),
            min(b.particle.voxel_size for b in scene.bodies.values()))


def test_the_single_grain_starts_touching_both_plates_and_both_carry_it_to_the_first_fracture():
    """The sphere starts touching (no node inside anything, the top plate on the highest node, the bottom one
    on the lowest, to 1e-9 of a voxel) and, at 2 m/s, both plates carry load from the second row (40 steps,
    80 nm of travel) to the first fracture: the top plate's force never drops to zero (it would, were the
    grain free)."""
    setup = SingleSphereSetup(grain_voxels=10, strength=STRENGTH)
    scene = setup.build()
    nodes, top, bottom, h = _nodes_and_plates(scene)
    assert nodes[:, 2].max() == pytest.approx(top, abs=1e-9 * h)
    assert nodes[:, 2].min() == pytest.approx(bottom, abs=1e-9 * h)
    rows, ev = _plate_forces_to_first_fracture(setup, scene)
    assert len(rows) >= 5
    loaded = rows[1:]
    assert np.all(loaded[:, 1] > 0.0), loaded[loaded[:, 1] <= 0.0][:3]
    assert np.all(loaded[:, 2] > 0.0), loaded[loaded[:, 2] <= 0.0][:3]


#: The unbalanced force ratio below which the seated grains count as at rest (the set-up's default).
SEATING_TOLERANCE = 0.01


def test_the_three_grains_are_seated_at_rest_and_both_plates_carry_them_from_the_first_row_to_the_first_fracture():
    """Seated (gravity and a 0.02 N preload, no breakage), the three grains end with an unbalanced force ratio
    below :data:`SEATING_TOLERANCE`, both plates carrying the preload within 10 %, the grains standing still,
    no node deeper than a hundredth of a voxel in a plate, the clock at 0 and the report in the run's
    parameters. Loaded at 2 m/s from there,
    both plates carry load from the first row (20 steps, 40 nm of travel) to the first fracture: the top
    plate's force never drops to zero (before the seating, at 10 voxels, both plates were unloaded between
    about 9 and 36 µm of travel as the stack came apart sideways)."""
    setup = ThreeParticleSetup(grain_voxels=10, strength=STRENGTH)
    assert setup.seating and setup.seating_tolerance == SEATING_TOLERANCE
    scene = setup.build()
    rep = scene.info["seating"]
    assert rep.converged
    assert rep.unbalanced < SEATING_TOLERANCE
    assert rep.top_force == pytest.approx(setup.seating_force, rel=0.1)
    assert rep.bottom_force == pytest.approx(setup.seating_force, rel=0.1)
    assert scene.time == 0.0 and scene.step == 0
    for b in scene.bodies.values():
        assert np.all(b.vel == 0.0) and np.all(b.angvel == 0.0)
    nodes, top, bottom, h = _nodes_and_plates(scene)
    assert top - 0.01 * h < nodes[:, 2].max() < top + 0.01 * h
    assert bottom - 0.01 * h < nodes[:, 2].min() < bottom + 0.01 * h
    assert scene.walls[scene.top_wall].velocity[2] == -setup.top_velocity
    from idem_yade.runner.assembly import run_params

    assert run_params(setup, "standalone", scene)["seating"] == rep.as_dict()  # (in the outputs of either host)
    rows, ev = _plate_forces_to_first_fracture(setup, scene)
    assert len(rows) >= 5
    assert np.all(rows[:, 1] > 0.0), rows[rows[:, 1] <= 0.0][:3]
    assert np.all(rows[:, 2] > 0.0), rows[rows[:, 2] <= 0.0][:3]


def test_the_unbalanced_force_ratio_is_zero_at_rest_and_one_for_a_grain_pushed_from_one_side():
    """A sphere resting on a plate under gravity (settled, strong damping): ratio below 1e-3; the same sphere
    pushed down by a plate with nothing below it is not in equilibrium: ratio 1 to 1e-9; a grain in
    flight counts as 1; a step without details is refused."""
    from idem_yade.experiments.seating import unbalanced_force_ratio
    from idem_yade.mechanics.integrator import Engine
    from idem_yade.mechanics.scene import Scene

    setup = SingleSphereSetup(grain_voxels=10, strength=STRENGTH)
    (p,) = [b.particle for b in setup.build().bodies.values()]
    lo = p.nodes.min(axis=0)
    scene = Scene(material=setup.material(setup.d0), gravity=(0.0, 0.0, -9.81), dt=1e-9, damping=0.9)
    scene.add_body(p, (0.0, 0.0, -lo[2]))
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), role="bottom")
    eng = Engine(scene)
    eng.step(20000)
    eng.step(1, want_details=True)
    assert unbalanced_force_ratio(eng) < 1e-3
    eng.step(1)
    with pytest.raises(ValueError, match="want_details"):
        unbalanced_force_ratio(eng)
    free = Scene(material=setup.material(setup.d0), gravity=(0.0, 0.0, 0.0), dt=1e-9, damping=0.0)
    free.add_body(p, (0.0, 0.0, -lo[2] - 1e-7))  # a tenth of a micrometre into the plate above it, none below
    free.add_wall((0.0, 0.0, p.nodes[:, 2].max() - lo[2] - 1e-7 - 1e-7), (0.0, 0.0, -1.0), role="top")
    eng = Engine(free, allow_overlap=True, overlap_tolerance=math.inf)
    eng.step(1, want_details=True)
    assert unbalanced_force_ratio(eng) == pytest.approx(1.0, abs=1e-9)
    flying = Scene(material=setup.material(setup.d0), gravity=(0.0, 0.0, -9.81), dt=1e-9)
    flying.add_body(p, (0.0, 0.0, 1e-3))
    eng = Engine(flying)
    eng.step(1, want_details=True)
    assert unbalanced_force_ratio(eng) == 1.0


def test_seating_refuses_bad_parameters_naming_them():
    with pytest.raises(ValueError, match="seating_force"):
        ThreeParticleSetup(seating_force=0.0)
    with pytest.raises(ValueError, match="seating_tolerance"):
        ThreeParticleSetup(seating_tolerance=1.5)
    with pytest.raises(ValueError, match="seating"):
        ThreeParticleSetup(seating="maybe")
    from idem_yade.experiments.seating import seat_stack

    scene = ThreeParticleSetup(grain_voxels=10, seating=False).build()
    with pytest.raises(ValueError, match="preload"):
        seat_stack(scene, preload=-1.0)
    with pytest.raises(ValueError, match="tolerance"):
        seat_stack(scene, preload=0.02, tolerance=float("nan"))
