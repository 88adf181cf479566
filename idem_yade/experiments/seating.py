"""Seating a stack of grains between plates: from touching to at rest, before the loading (issue 28).

Contract: :func:`seat_stack` takes a scene whose grains are placed touching (no overlap)
in a box (a fixed ``bottom`` wall, a ``top`` wall, four side walls normal to x and y)
and lets them settle quasi-statically under gravity and a small preload of the top
wall, in the standalone engine, without breakage. It returns a :class:`SeatingReport`
(also ``scene.info["seating"]``) and leaves the scene at rest: the grains' velocities
zeroed, both plates in contact, the clock at zero (the loading's step 0 is the seated
state), each wall's ``initial_point`` where it rests, so a host (standalone or YADE)
starts the loading from equilibrium. Units are SI.

Why: grains placed touching rest each on one contact point that is not, in general,
under its centroid; loaded so, a stack of three comes apart sideways (both plates
unloaded after about 15 µm of travel at 2 m/s, 48 voxels). Seated, each grain rests on
the contacts that hold it, and the loading starts from a state in equilibrium.

Method: the oedometer's seating (:func:`~idem_yade.experiments.packing.settle_box`, the
side walls standing still: a softer contact with a larger time step, the top wall
servo-controlled to the preload, then the loads and the real contact law restored),
followed by a settling with the real law, the run's time step and damping, the top wall
still held at the preload, until the grains are in equilibrium: the unbalanced force
ratio (:func:`unbalanced_force_ratio`) below ``tolerance`` over three chunks in a row
and both plates carrying at least half the preload.
"""

from __future__ import annotations

import logging
import math
import time as _time
from dataclasses import asdict, dataclass

import numpy as np

from ..mechanics.contact import critical_timestep
from ..mechanics.integrator import Engine
from . import packing

__all__ = ["SeatingReport", "seat_stack", "unbalanced_force_ratio"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SeatingReport:
    """What a seating did and where it left the grains.

    Attributes
    ----------
    preload : float
        Force the top wall was held at, N.
    top_force, bottom_force : float
        Force the grains put on the top and bottom walls at the end, N.
    unbalanced : float
        Unbalanced force ratio at the end (:func:`unbalanced_force_ratio`), dimensionless.
    tolerance : float
        The ratio asked for.
    converged : bool
        Whether the ratio and the plates' forces were reached within the step budget.
    steps : int
        Steps of the seating (soft law, then real law).
    real_steps : int
        Of them, the steps with the real contact law and time step.
    travel : float
        Distance the top wall moved down while seating, m.
    max_displacement : float
        Largest displacement of a grain's centroid while seating, m.
    kinetic_energy : float
        Kinetic energy of the grains before their velocities were zeroed, J.
    max_overlap : float
        Deepest node overlap at the end, m.
    seconds : float
        Wall-clock time of the seating, s.
    """

    preload: float
    top_force: float
    bottom_force: float
    unbalanced: float
    tolerance: float
    converged: bool
    steps: int
    real_steps: int
    travel: float
    max_displacement: float
    kinetic_energy: float
    max_overlap: float
    seconds: float

    def as_dict(self):
        """The report as a dict of plain values (HDF5 attributes, JSON)."""
        return asdict(self)

    def summary(self):
        return (f"seated under {self.preload:.3g} N in {self.steps:,} steps ({self.real_steps:,} with the real law, "
                f"{self.seconds:.1f} s): unbalanced force ratio {self.unbalanced:.2e} (tolerance {self.tolerance:g}), "
                f"top plate {self.top_force:.4g} N, bottom plate {self.bottom_force:.4g} N, top wall down "
                f"{self.travel * 1e6:.2f} µm, grains moved up to {self.max_displacement * 1e6:.1f} µm"
                + ("" if self.converged else " — NOT at rest within the step budget"))


def unbalanced_force_ratio(engine):
    """The largest, over the free grains, of ``|F + m g| / Σ|f|`` at the engine's last step.

    ``F`` is the grain's contact force (walls and grains), ``m g`` its weight, ``Σ|f|``
    the sum of the magnitudes of the node forces on it: 0 in equilibrium, 1 for a grain
    pushed from one side only. A grain without contact counts as 1. The last step must
    have been run with ``want_details=True`` (the node forces).

    Returns
    -------
    float
        Dimensionless, in [0, 1] (up to round-off).
    """
    res = engine.last_contacts
    if res is None or not res.has_details:
        raise ValueError("unbalanced_force_ratio needs the engine's last step run with want_details=True")
    g = np.asarray(engine.scene.gravity, dtype=np.float64)
    worst = 0.0
    for row, i in enumerate(engine.ids.tolist()):
        if engine.fixed[row]:
            continue
        nodes = res.node_forces(i)
        scale = float(np.linalg.norm(nodes.force, axis=1).sum()) if len(nodes.force) else 0.0
        net = np.asarray(res.force[row], dtype=np.float64) + g / engine.inv_mass[row]
        worst = max(worst, float(np.linalg.norm(net)) / scale if scale > 0.0 else 1.0)
    return worst


def _check(name, value, *, positive=True):
    v = float(value)
    if not math.isfinite(v) or (v <= 0.0 if positive else v < 0.0):
        raise ValueError(f"{name} must be finite and {'> 0' if positive else '>= 0'}, got {value!r}")
    return v


def _to_rest(engine, stress, preload, tolerance, speed, chunk, max_steps, label):
    """Servo the top wall to ``stress`` (Pa) and run until the unbalanced force ratio is below ``tolerance`` and both
    plates carry half the ``preload`` (N), three chunks in a row; ``(steps, at rest, ratio, (top, bottom) force N)``."""
    scene = engine.scene
    box = packing._Box(engine)
    rows = [int(np.flatnonzero(engine.wall_ids == w)[0]) for w in (box.top, box.bottom)]
    normals = [scene.walls[w].normal for w in (box.top, box.bottom)]
    calm = done = 0
    ratio, forces = math.inf, (0.0, 0.0)
    while done < max_steps:
        box.servo(stress, speed, sides=False)
        engine.step(chunk - 1)
        engine.step(1, want_details=True)
        done += chunk
        ratio = unbalanced_force_ratio(engine)
        forces = tuple(-float(engine.wall_force[r] @ n) for r, n in zip(rows, normals))
        calm = calm + 1 if ratio < tolerance and min(forces) >= 0.5 * preload else 0
        log.debug("seating (%s law): %d steps, unbalanced force ratio %.3g, plates %.4g / %.4g N", label, done, ratio,
                  *forces)
        if calm >= 3:
            return done, True, ratio, forces
    log.warning("seating (%s law): the grains did not come to rest under %.3g N within %d steps (unbalanced force "
                "ratio %.3g, plates %.4g / %.4g N)", label, preload, max_steps, ratio, *forces)
    return done, False, ratio, forces


def seat_stack(scene, *, preload, tolerance=0.01, seating_speed=0.05, walls_mu=None, chunk=500,
               max_steps=400_000, packing_stiffness=0.01, soft_damping=0.7):
    """Let grains placed touching settle under gravity and a top-wall preload; leave the scene at rest.

    Parameters
    ----------
    scene : Scene
        Grains in place without overlaps (checked: ValueError naming the pairs), a
        ``bottom`` and a ``top`` wall and four side walls normal to x and y. Its time
        step, damping and gravity are those of the loading that follows.
    preload : float
        Force the top wall holds while seating, N (> 0): small against the loads of
        the test (a thousandth of them), large against the grains' weight.
    tolerance : float
        Unbalanced force ratio (:func:`unbalanced_force_ratio`) at which the grains are
        at rest, dimensionless (> 0).
    seating_speed : float
        Fastest the top wall moves while seating, m/s.
    walls_mu : float or None
        Friction on the walls (None: the grains').
    chunk : int
        Steps between two looks at the ratio.
    max_steps : int
        Step budget of each phase (a warning, and ``converged=False``, past it).
    packing_stiffness, soft_damping : float
        Contact stiffness (a fraction of the real one) and local damping of the first,
        soft phase.

    Returns
    -------
    SeatingReport
        Also ``scene.info["seating"]``. Grains and walls stand still at the end, the
        scene's ``time`` and ``step`` are 0 and each wall's ``initial_point`` is its
        point; the caller sets the loading wall's velocity.
    """
    preload = _check("preload", preload)
    tolerance = _check("tolerance", tolerance)
    seating_speed = _check("seating_speed", seating_speed)
    chunk, max_steps = int(chunk), int(max_steps)
    if chunk < 2 or max_steps < chunk:
        raise ValueError(f"chunk must be >= 2 and max_steps >= chunk, got chunk={chunk!r}, max_steps={max_steps!r}")
    t0 = _time.perf_counter()
    start = {i: b.pos.copy() for i, b in scene.bodies.items()}
    top0 = float(scene.walls[scene.top_wall].point[2])
    material = scene.material
    dt, damping, gravity = float(scene.dt), float(scene.damping), -float(scene.gravity[2])
    real = packing._material_params(material, walls_mu=walls_mu)
    lx, ly, _ = packing._Box(Engine(scene, params=real)).dims()  # (refuses overlapping grains)
    stress = preload / (lx * ly)
    v_s = float(sum(b.particle.volume for b in scene.bodies.values()))
    # 1. the soft contact (a larger time step) to rest under the preload: the grains slide and
    #    roll into the contacts that hold them
    ps = float(packing_stiffness)
    soft = packing._material_params(material, stiffness=ps, walls_mu=walls_mu)
    scene.dt = min(critical_timestep([b.particle for b in scene.bodies.values()], soft.kn, soft.ks), 50.0 * dt)
    scene.damping = float(soft_damping)
    engine = Engine(scene, params=soft)
    soft_steps, _, _, _ = _to_rest(engine, stress, preload, tolerance, seating_speed, chunk, max_steps, "soft")
    # 2. the loads lowered to the scaled ones and the real law (the oedometer's phases 3-4)
    run = packing._Packing(engine, dict(phase="unload", k=1, steps=0, settle=None), packing._Progress(None, 0.0, None))
    packing._to_real_law(run, v_s, material=material, gravity=gravity, dt=dt, damping=damping, ps=ps,
                         seating_stress=stress, seating_speed=seating_speed, walls_mu=walls_mu,
                         budget=max_steps, chunk=chunk, sides=False)
    # 3. with the real law, the run's step and damping, the top wall still at the preload, to equilibrium
    engine = run.engine
    done, calm, ratio, forces = _to_rest(engine, stress, preload, tolerance, seating_speed, chunk, max_steps, "real")
    done += run.vars["steps"]
    max_overlap = float(engine.last_contacts.max_overlap)
    engine.sync()
    ke = float(scene.kinetic_energy())
    for b in scene.bodies.values():
        b.vel = np.zeros(3)
        b.angvel = np.zeros(3)
    for w in scene.walls.values():
        w.velocity = np.zeros(3)
        w.initial_point = w.point.copy()
    scene.time, scene.step = 0.0, 0
    moved = max((float(np.linalg.norm(b.pos - start[i])) for i, b in scene.bodies.items()), default=0.0)
    report = SeatingReport(preload=preload, top_force=forces[0], bottom_force=forces[1], unbalanced=float(ratio),
                           tolerance=tolerance, converged=bool(calm), steps=soft_steps + done, real_steps=done,
                           travel=top0 - float(scene.walls[scene.top_wall].point[2]), max_displacement=moved,
                           kinetic_energy=ke, max_overlap=max_overlap, seconds=_time.perf_counter() - t0)
    scene.info.pop("packing", None)  # (settle_box's report of its own phase; this one is the seating's)
    scene.info["seating"] = report
    log.info("%s", report.summary())
    return report
