"""Packing grains into a box without overlaps: a loose lattice, then radius expansion to a stated porosity.

Contract: :func:`pack_box` takes full-size particles and their orientations and returns a
:class:`~idem_yade.mechanics.scene.Scene` of those particles at rest in a rigid box (four
side walls, a base named ``bottom`` and a loading wall named ``top``, resting on the
grains under a small seating stress), together with a :class:`PackingReport` (porosity,
void ratio, coordination number, what was done). :func:`settle_box` does only the last
phase (seating) for grains given in their places, as the grains of a labelled CT image
are. Both run the standalone engine; the returned scene starts a loading run from rest,
in either host. Units are SI.

The method is the radius expansion method of the DEM literature (PFC's "radius
expansion", YADE's ``growParticles``; e.g. Itasca, *PFC3D manual*; Thornton 2000):

1. **Box.** The box's section ``lx × ly`` is given; its height is set by the target
   porosity ``n``: ``H = V_s / ((1 - n) lx ly)``, ``V_s`` the grains' volume.
2. **Loose lattice.** The grains are shrunk by a factor ``s0`` and put one per cell of a
   regular lattice filling the box, in random cells, turned as given; ``s0`` is chosen so
   that no grain can reach the next cell (bounding spheres), and the start is checked for
   overlaps as every engine start is (overlapping grains are refused).
3. **Expansion.** The grains grow back to full size in small steps (a quarter voxel of
   surface growth per step, at about ``growth_speed``), with a softer contact
   (``packing_stiffness`` × the node stiffness: a larger stable time step), a packing
   friction and a higher local damping, so that they push each other into a random pack
   instead of building deep overlaps. A grain's image is grown by scaling its voxel
   size (:func:`scaled_particle`): the same image, the same nodes, larger. Once the pack
   jams, the top and side walls hold the seating stress (servos), so that no stress
   builds up beyond it.
4. **Friction control.** At rest under the seating stress, the friction is lowered step
   by step while the pack is looser than the target (as in YADE's triaxial tutorial).
5. **The real law.** The loads (the walls' stress and gravity) are lowered slowly to
   ``packing_stiffness`` times the real ones, so the soft overlaps become those of the
   real contacts under the real loads; then the real stiffness, friction, time step and
   damping take over, the side walls stand still (the oedometer's ring), the top wall
   rests on the pack at the seating stress, and the velocities are zeroed.

With a packing friction the pack jams at a porosity that depends on it (frictionless
grains jam densest): the report gives the porosity reached, and a warning says so when
it misses the target by more than ``porosity_tolerance``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time as _time
from dataclasses import dataclass

import numpy as np

from ..mechanics.contact import ContactParams, coordination_number
from ..mechanics.integrator import Engine
from ..mechanics.scene import Material, Scene
from ..particles.frames import matrix_to_quat
from ..particles.particle import ImageParticle

__all__ = ["PackingReport", "pack_box", "settle_box", "scaled_particle", "lattice_cells", "pack_state"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PackingReport:
    """What a packing did and what it reached.

    Attributes
    ----------
    method : str
        ``"radius_expansion"`` or ``"settling"`` (grains given in place).
    target_porosity : float or None
        The porosity asked for (None when settling grains in place).
    porosity : float
        ``1 - V_s / (lx ly H)`` at the end, ``H`` the distance between base and top wall.
    void_ratio : float
        ``n / (1 - n)``.
    coordination_number : float
        Grain–grain contacts per grain (walls left out), at the end.
    mechanical_coordination_number : float
        The same without rattlers (Thornton 2000).
    n_grains : int
    height : float
        Sample height ``H``, m.
    area : float
        Box section ``lx ly``, m².
    solid_volume : float
        ``V_s``, m³.
    initial_scale : float
        ``s0``, the lattice's shrink factor (1 when settling).
    steps : int
        Engine steps of the packing.
    seating_stress : float
        Pa.
    top_stress : float
        Stress on the top wall at the end, Pa.
    max_overlap : float
        Deepest node overlap at the end, m (real stiffness).
    kinetic_energy : float
        J, before the velocities were zeroed.
    packing_friction : float
        The friction coefficient the pack came to rest with in the packing phase.
    seconds : float
        Wall-clock time of the packing.
    """

    method: str
    target_porosity: float | None
    porosity: float
    void_ratio: float
    coordination_number: float
    mechanical_coordination_number: float
    n_grains: int
    height: float
    area: float
    solid_volume: float
    initial_scale: float
    steps: int
    seating_stress: float
    top_stress: float
    max_overlap: float
    kinetic_energy: float
    packing_friction: float
    seconds: float

    def as_dict(self):
        return dict(self.__dict__)

    def summary(self):
        """One line for people."""
        t = "" if self.target_porosity is None else f" (target {self.target_porosity:.3f})"
        return (f"{self.method}: {self.n_grains} grains, porosity {self.porosity:.3f}{t}, e = {self.void_ratio:.3f}, "
                f"Z = {self.coordination_number:.2f} (mechanical {self.mechanical_coordination_number:.2f}), "
                f"H = {self.height * 1e3:.3f} mm, top stress {self.top_stress / 1e3:.1f} kPa, "
                f"packing friction {self.packing_friction:.3g}, "
                f"{self.steps:,} steps in {self.seconds:.0f} s")


def scaled_particle(particle, scale):
    """``particle`` with every length multiplied by ``scale`` (same image, larger or smaller voxels).

    The signed distance field, nodes, centroid and voxel size scale by ``s``, volume and
    mass by ``s³``, the principal moments by ``s⁵``; the mask, the principal axes, the
    nodes' count and normals are the same. Exact: the field of an image with voxels
    ``s h`` is ``s`` times the field with voxels ``h`` (the smoothing is in voxels).
    """
    if not isinstance(particle, ImageParticle):
        raise TypeError(f"particle must be an ImageParticle, got {type(particle).__name__}")
    s = float(scale)
    if not (math.isfinite(s) and s > 0.0):
        raise ValueError(f"scale must be finite and > 0, got {scale!r}")
    q = object.__new__(ImageParticle)
    for name in ImageParticle.__slots__:
        setattr(q, name, getattr(particle, name))
    q.voxel_size = particle.voxel_size * s
    q.node_spacing = particle.node_spacing * s
    q.volume = particle.volume * s**3
    q.mass = particle.mass * s**3
    q.bounding_radius = particle.bounding_radius * s
    q.equivalent_diameter = particle.equivalent_diameter * s
    for name, power in (("field", 1), ("field_origin", 1), ("origin", 1), ("centroid", 1), ("nodes", 1),
                        ("inertia", 5)):
        a = np.asarray(getattr(particle, name)) * s**power
        a.flags.writeable = False
        setattr(q, name, a)
    return q


def lattice_cells(n, lx, ly, height):
    """The coarsest regular lattice of at least ``n`` cubic cells in an ``lx × ly × height`` box.

    Returns ``(cell, (nx, ny, nz))``: the cell edge (m) and the counts along x, y, z.
    """
    best = None
    for nx in range(1, 4 * int(math.ceil(n ** (1.0 / 3.0))) + 8):
        c = lx / nx
        ny = int(ly // c)
        nz = int(height // c)
        if ny < 1 or nz < 1:
            continue
        if nx * ny * nz >= n and (best is None or c > best[0]):
            best = (c, (nx, ny, nz))
        # a finer lattice along y or z only: try the edge set by those sides too
        for c2 in (ly / max(ny, 1), height / max(nz, 1)):
            if c2 <= 0.0:
                continue
            a, b, d = int(lx // c2), int(ly // c2), int(height // c2)
            if a * b * d >= n and (best is None or c2 > best[0]):
                best = (c2, (a, b, d))
    if best is None:
        raise ValueError(f"no lattice of {n} cells fits a {lx:.3g} × {ly:.3g} × {height:.3g} m box")
    return best


class _Box:
    """The six walls of a packing box in an engine: dimensions, stresses and servos.

    Walls: ``bottom`` (z = 0, fixed), ``top``, and two side walls normal to x and to y.
    """

    def __init__(self, engine):
        self.engine = engine
        scene = engine.scene
        self.top, self.bottom = scene.top_wall, scene.bottom_wall
        if self.top is None or self.bottom is None:
            raise ValueError("a packing box needs its top and bottom walls named (Scene.set_loading_walls)")
        side = [i for i in scene.walls if i not in (self.top, self.bottom)]
        self.x = sorted((i for i in side if abs(scene.walls[i].normal[0]) > 0.5),
                        key=lambda i: scene.walls[i].point[0])
        self.y = sorted((i for i in side if abs(scene.walls[i].normal[1]) > 0.5),
                        key=lambda i: scene.walls[i].point[1])
        if len(self.x) != 2 or len(self.y) != 2:
            raise ValueError("a packing box needs two side walls normal to x and two normal to y")

    def _coord(self, wid, axis):
        e = self.engine
        return float(e.wall_pos[e._wall_row(wid), axis])

    def dims(self):
        """``(lx, ly, H)`` now, m."""
        return (self._coord(self.x[1], 0) - self._coord(self.x[0], 0),
                self._coord(self.y[1], 1) - self._coord(self.y[0], 1),
                self._coord(self.top, 2) - self._coord(self.bottom, 2))

    def stress(self, wid):
        """Compressive stress the grains put on wall ``wid`` now, Pa."""
        lx, ly, h = self.dims()
        area = lx * ly if wid in (self.top, self.bottom) else (ly * h if wid in self.x else lx * h)
        e = self.engine
        return -float(e.wall_force[e._wall_row(wid)] @ e.scene.walls[wid].normal) / area

    def servo(self, stress, max_speed, *, sides):
        """Servo the top wall (and the four side walls if ``sides``) to ``stress`` (Pa) on their current areas;
        the other side walls stand still."""
        lx, ly, h = self.dims()
        e = self.engine
        e.set_wall_target(self.top, stress * lx * ly, max_speed=max_speed)
        for wid, area in [(w, ly * h) for w in self.x] + [(w, lx * h) for w in self.y]:
            if sides:
                e.set_wall_target(wid, stress * area, max_speed=max_speed)
            else:
                e.set_wall_velocity(wid, (0.0, 0.0, 0.0))

    def state(self, solid_volume):
        """``(porosity, H, top stress, Z, Z_mechanical, max overlap)``; the engine's last step must have details."""
        lx, ly, h = self.dims()
        res = self.engine.last_contacts
        return (1.0 - solid_volume / (lx * ly * h), h, self.stress(self.top), res.coordination_number(),
                res.coordination_number(mechanical=True), float(res.max_overlap))


def _box_walls(scene, lx, ly, top):
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), role="bottom")
    scene.add_wall((0.0, 0.0, top), (0.0, 0.0, -1.0), role="top")
    scene.add_wall((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    scene.add_wall((lx, 0.0, 0.0), (-1.0, 0.0, 0.0))
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    scene.add_wall((0.0, ly, 0.0), (0.0, -1.0, 0.0))


def pack_state(engine, solid_volume):
    """``(porosity, height m, top stress Pa, Z, Z_mechanical, max overlap m)`` of a box scene's engine now.

    The box is the scene's base and top wall and four side walls normal to x and y;
    ``engine`` must just have run a step with contact details
    (``engine.step(1, want_details=True)``). Z counts grain–grain contacts only.
    """
    return _Box(engine).state(solid_volume)


def _new_settle():
    """A settling's progress (:func:`_settle`): steps done, chunks at rest in a row, the last porosity, the state now."""
    return {"done": 0, "calm": 0, "last": math.inf, "n": math.nan, "now": math.nan}


def _settle(box, solid_volume, stress, max_speed, max_steps, chunk, *, sides, tol=0.05, dn=2.0e-4, st=None,
            tick=None):
    """Servo the box's walls to ``stress`` (Pa) and run until the pack is at rest under it.

    At rest: over three chunks in a row the top wall's stress is within ``tol`` of the
    target and the porosity changes by less than ``dn``. The servos' forces follow the
    walls' areas every chunk. ``st`` (:func:`_new_settle`, updated in place) is where a
    settling resumes from; ``tick()`` is called after every chunk (a checkpoint may be
    written). Returns ``(steps, porosity)``.
    """
    engine = box.engine
    st = _new_settle() if st is None else st
    while st["done"] < max_steps:
        box.servo(stress, max_speed, sides=sides)
        engine.step(chunk - 1)
        engine.step(1, want_details=True)
        st["done"] += chunk
        n, _, now, *_ = box.state(solid_volume)
        st["n"], st["now"] = n, now
        log.debug("settling: %d steps, porosity %.5f, top stress %.4g Pa (target %.4g), Z %.2f", st["done"], n, now,
                  stress, engine.last_contacts.coordination_number())
        st["calm"] = st["calm"] + 1 if abs(now - stress) <= tol * stress and abs(n - st["last"]) < dn else 0
        st["last"] = n
        if st["calm"] >= 3:
            break
        if tick is not None:
            tick()
    else:
        log.warning("the pack did not come to rest under %.3g Pa within %d steps (top stress %.3g Pa)", stress,
                    max_steps, st["now"])
    return st["done"], st["n"]


def _material_params(material, *, stiffness=1.0, friction=None, walls_mu=None):
    """The material's contact law with its stiffness scaled and, if given, one friction for grains and walls."""
    p = ContactParams.from_material(material, mu_wall=walls_mu)
    kw = dict(kn=p.kn * stiffness, ks=p.ks * stiffness)
    if friction is not None:
        kw.update(mu=float(friction), mu_wall=float(friction))
    return dataclasses.replace(p, **kw)


#: Called with the packing's progress after each checkpoint it writes (tests stop a packing there).
_AFTER_CHECKPOINT = None

#: Wall-clock seconds between a packing's checkpoints (:func:`pack_box`'s default; one of 125
#: grains, their fields included, is 60 MB and takes about 4 s to write here: 3 % of the time).
CHECKPOINT_SECONDS = 120.0


class _Progress:
    """A packing's progress (``vars``: its phase, stage, counters) and where it is kept.

    ``store`` (None: nowhere) keeps one state: ``store.read()`` gives it back or None,
    ``store.write(state)`` replaces it (atomically), ``store.remove()`` deletes it, and
    ``str(store)`` names it (:class:`idem_yade.results.checkpoint.ProgressFile` is one, an
    HDF5 file). ``tick(engine)`` writes the scene and the engine's state
    (:meth:`Scene.get_state <idem_yade.mechanics.scene.Scene.get_state>`,
    :meth:`Engine.get_state <idem_yade.mechanics.integrator.Engine.get_state>`) and
    ``vars``, at most every ``seconds`` of wall time; ``load()`` gives the saved
    ``(engine, vars)`` back if the store holds this packing's (``key``, its inputs), and
    refuses another packing's, naming the store; ``done()`` removes it.
    """

    def __init__(self, store, seconds, key):
        self.store = store
        self.seconds = float(seconds)
        if not (math.isfinite(self.seconds) and self.seconds >= 0.0):
            raise ValueError(f"checkpoint_seconds must be a finite time >= 0 s, got {seconds!r}")
        self.key = key
        self.vars = {}
        self._last = _time.perf_counter()

    def load(self):
        state = None if self.store is None else self.store.read()
        if state is None:
            return None
        saved = (state.get("packing") or {}).get("key")
        if saved is None or not _same_key(saved, self.key):
            raise ValueError(f"{self.store} is the checkpoint of another packing (other grains or parameters): "
                             "delete it to pack these grains from the start")
        scene = Scene.from_state(state["scene"])
        # (no start-up checks: they ran at the start of the packing)
        engine = Engine(scene, params=state["params"], allow_large_dt=True, allow_overlap=True,
                        overlap_tolerance=math.inf)
        engine.set_state(state["engine"])
        return engine, dict(state["packing"]["vars"])

    def tick(self, engine):
        if self.store is None or _time.perf_counter() - self._last < self.seconds:
            return
        engine_state = engine.get_state()  # (packs bodies changed in the scene first)
        engine.sync()
        self.store.write({"packing": {"key": self.key, "vars": dict(self.vars)}, "scene": engine.scene.get_state(),
                          "params": engine.params, "engine": engine_state})
        self._last = _time.perf_counter()
        log.info("packing checkpoint: %s, %s", self.vars.get("phase"), self.store)
        if _AFTER_CHECKPOINT is not None:
            _AFTER_CHECKPOINT(dict(self.vars))

    def done(self):
        if self.store is not None:
            self.store.remove()


def _same_key(a, b):
    if set(a) != set(b):
        return False
    return all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)


def _to_real_law(run, v_s, *, material, gravity, dt, damping, ps, seating_stress, seating_speed, walls_mu,
                 budget, chunk, sides):
    """Phases 3 and 4 of :func:`pack_box` from a soft host at rest under the seating stress (``run``: a
    :class:`_Packing`, which holds the engine, the progress and its checkpoint). Returns the box of the real engine."""
    v = run.vars
    scene = run.engine.scene
    if v["phase"] == "unload":
        # 3. unload slowly (geometrically, over 20 chunks) to the scaled loads: the soft
        #    overlaps become those of the real contacts under the real loads
        engine = run.engine
        box_ = _Box(engine)
        engine.sync()
        while v["k"] <= 20:
            k = v["k"]
            scene.gravity = np.array([0.0, 0.0, -float(gravity) * ps ** (k / 20.0)])
            engine.sync_from_scene()
            box_.servo(seating_stress * ps ** (k / 20.0), seating_speed, sides=sides)
            engine.step(chunk - 1)
            engine.step(1, want_details=True)
            log.debug("unloading: porosity %.5f, top stress %.4g Pa, Z %.2f, max overlap %.3g",
                      *np.array(box_.state(v_s))[[0, 2, 3, 5]])
            engine.sync()
            v["k"] = k + 1
            v["steps"] += chunk
            run.tick()
        v["phase"], v["settle"] = "real", None
    if v["phase"] == "real":
        if v["settle"] is None:
            # 4. the real law; the side walls stand still (the oedometer's ring)
            scene.dt = float(dt)
            scene.damping = float(damping)
            scene.gravity = np.array([0.0, 0.0, -float(gravity)])
            # the overlaps left are those of the real contacts under the real loads (phase 3)
            run.engine = Engine(scene, params=_material_params(material, walls_mu=walls_mu), allow_overlap=True,
                                overlap_tolerance=math.inf)
            v["settle"] = _new_settle()
        more, _ = _settle(_Box(run.engine), v_s, seating_stress, seating_speed, budget, chunk, sides=False,
                          st=v["settle"], tick=run.tick)
        v["steps"] += more
        v["phase"], v["settle"] = "report", None
    return _Box(run.engine)


class _Packing:
    """The engine a packing runs on (a new one for each contact law), its progress and the checkpoint of both."""

    def __init__(self, engine, vars, progress):
        self.engine = engine
        self.vars = vars
        self.progress = progress
        progress.vars = vars

    def tick(self):
        self.progress.tick(self.engine)


def pack_box(particles, rotations, *, box, porosity, material=None, gravity=9.81, dt=1.0e-9, damping=0.5,
             dt_mode="adaptive", dt_safety=0.7, seed=0, packing_stiffness=0.01, packing_friction=None, packing_damping=0.7, growth_speed=0.5,
             seating_stress=20.0e3, seating_speed=0.5, walls_mu=None, porosity_tolerance=0.01,
             max_steps=2_000_000, metas=None, checkpoint=None, checkpoint_seconds=None):
    """Pack full-size particles into a box to a target porosity by radius expansion.

    Parameters
    ----------
    particles : sequence of ImageParticle
        The grains at full size.
    rotations : (N, 3, 3) float
        Their body → world orientations.
    box : (2,) float
        Section ``lx, ly`` of the box at the start, m (the packing may move the side
        walls by a little; the report gives the final box).
    porosity : float
        Target porosity in (0, 1).
    material : Material
        The grains' material (the real contact law); default Table 1.
    gravity : float
        m/s², along −z.
    dt, damping : float
        Time step (s) and local damping of the run that follows (the packing's own time
        step is the critical one of its softer contact).
    dt_mode, dt_safety :
        The time-step rule of the run that follows (:class:`~idem_yade.mechanics.scene.Scene`).
    seed : int
        Seed of the lattice cells' assignment.
    packing_stiffness : float
        ``ps``: node stiffness of the packing as a fraction of the material's (0.01).
    packing_friction : float or None
        Friction coefficient at the start of the packing; None: the material's.
    packing_damping : float
        Local damping during the packing (0.7).
    growth_speed : float
        Speed at which the grains' surfaces grow, m/s (0.5).
    seating_stress : float
        Stress the walls hold the pack with at the end, Pa (20 kPa).
    seating_speed : float
        Largest speed of a servo-controlled wall during the packing, m/s.
    walls_mu : float or None
        Friction on the walls in the run that follows (None: the grains').
    porosity_tolerance : float
        The packing stops lowering the friction once the porosity is within this of the
        target, and warns when it ends further from it.
    max_steps : int
        Bound on the packing's steps.
    metas : sequence of dict or None
        Metadata of each body (``original``, ``strength``, ...).
    checkpoint : store or None
        Where the packing keeps its progress (:class:`_Progress`'s ``store``, e.g.
        :class:`idem_yade.results.checkpoint.ProgressFile`), written at most every
        ``checkpoint_seconds``: a packing started again with the same grains and
        parameters and a store that holds a progress resumes from it, bit for bit,
        instead of from the start (another packing's is refused). Removed once the pack
        is done.
    checkpoint_seconds : float or None
        Wall-clock seconds between checkpoints (0: after every chunk of steps); None:
        :data:`CHECKPOINT_SECONDS`.

    Returns
    -------
    scene : Scene
        The packed grains at rest (velocities zero) in the box, the base named
        ``bottom`` and the top wall ``top``; ``scene.info["packing"]`` is the report.
    report : PackingReport

    Notes
    -----
    The phases:

    1. Radius expansion in the closed box of the target porosity, with the softer
       contact. As soon as the pack jams (the walls carry more than the seating stress on
       average), the top and side walls are servo-controlled to the seating stress, so no
       stress builds up beyond it, and the growth goes on.
    2. At full size, the pack comes to rest under the seating stress on all five walls;
       the friction is then lowered in steps (× 0.6, then 0) while the pack is looser
       than the target, each time until it is at rest again ("friction control", as in
       YADE's triaxial tutorial).
    3. The walls' stress and gravity are lowered to ``ps`` times the real ones: the soft
       overlaps become those of the real contacts under the real loads.
    4. The real contact law, friction, gravity, time step and damping; the side walls
       stand still (the oedometer's rigid ring), the top wall rests on the pack at the
       seating stress until it is at rest.
    """
    from ..mechanics.contact import critical_timestep

    t_start = _time.perf_counter()
    particles = list(particles)
    n = len(particles)
    if n < 1:
        raise ValueError("pack_box needs at least one particle")
    rotations = np.asarray(rotations, dtype=np.float64).reshape(n, 3, 3)
    material = Material() if material is None else material
    lx, ly = (float(v) for v in box)
    for name, v in (("box side", lx), ("box side", ly), ("growth_speed", growth_speed),
                    ("packing_stiffness", packing_stiffness), ("seating_stress", seating_stress),
                    ("seating_speed", seating_speed), ("dt", dt)):
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    if not (0.0 < porosity < 1.0):
        raise ValueError(f"porosity must be in (0, 1), got {porosity!r}")
    if not (0.0 <= packing_damping < 1.0):
        raise ValueError(f"packing_damping must be in [0, 1), got {packing_damping!r}")
    ps = float(packing_stiffness)
    mu = material.mu if packing_friction is None else float(packing_friction)
    if not (math.isfinite(mu) and mu >= 0.0):
        raise ValueError(f"packing_friction must be finite and >= 0, got {packing_friction!r}")
    v_s = float(sum(p.volume for p in particles))
    height = v_s / ((1.0 - porosity) * lx * ly)
    # radius of each grain's nodes (plus a voxel: the trilinear surface bulges a little)
    radius = np.array([float(np.linalg.norm(p.nodes, axis=1).max()) + p.voxel_size for p in particles])
    cell, (nx, ny, nz) = lattice_cells(n, lx, ly, height)
    s0 = min(1.0, 0.98 * cell / (2.0 * float(radius.max())))
    if s0 < 0.25:
        log.warning("the largest grain is %.1f cells across: the lattice starts at %.2f of full size "
                    "(a wide grading packs slowly this way)", 2 * radius.max() / cell, s0)
    soft = _material_params(material, stiffness=ps, friction=mu)
    # what makes a checkpoint this packing's: the grains and every parameter of the packing
    key = dict(volumes=np.array([p.volume for p in particles]), rotations=rotations,
               numbers=np.array([lx, ly, porosity, gravity, dt, damping, dt_safety, seed, ps, mu, packing_damping,
                                 growth_speed, seating_stress, seating_speed, -1.0 if walls_mu is None else walls_mu,
                                 porosity_tolerance, max_steps, material.mu, material.kn, material.ks,
                                 material.density], dtype=np.float64), dt_mode=str(dt_mode))
    progress = _Progress(checkpoint, CHECKPOINT_SECONDS if checkpoint_seconds is None else checkpoint_seconds, key)
    saved = progress.load()
    if saved is None:
        rng = np.random.default_rng(seed)
        cells = rng.permutation(nx * ny * nz)[:n]
        ci = np.stack(np.unravel_index(cells, (nx, ny, nz)), axis=1)
        # Strategy: centres at the cell centres (cells stretched to fill the box), jittered
        # within what each cell leaves free around the shrunk grain
        size = np.array([lx / nx, ly / ny, height / nz])
        slack = np.maximum(0.5 * size[None, :] - s0 * radius[:, None], 0.0)
        pos = (ci + 0.5) * size + rng.uniform(-0.9, 0.9, (n, 3)) * slack
        metas = [dict(m) for m in metas] if metas is not None else [{"parent": -1, "generation": 0, "original": k}
                                                                     for k in range(n)]
        small = [scaled_particle(p, s0) for p in particles]
        scene = Scene(material=material, gravity=(0.0, 0.0, -float(gravity)),
                      dt=min(critical_timestep(small, soft.kn, soft.ks), 50.0 * dt), damping=packing_damping,
                      dt_mode=dt_mode, dt_safety=dt_safety)
        for k, (p, r) in enumerate(zip(small, rotations)):
            scene.add_body(p, pos[k], matrix_to_quat(r), meta=metas[k])
        _box_walls(scene, lx, ly, height)
        engine = Engine(scene, params=soft)  # refuses overlapping starts (it cannot happen on the lattice)
        vars_ = dict(phase="expand", stage=0, jammed_at=None, steps=0, mu=mu, n_now=math.nan, k=1, settle=None)
    else:
        engine, vars_ = saved
        log.info("packing resumed from %s: phase %s, %d steps done", checkpoint, vars_["phase"], vars_["steps"])
    run = _Packing(engine, vars_, progress)
    v = run.vars
    scene = engine.scene
    bodies = list(scene.bodies.values())
    chunk = 500
    budget = max(10 * chunk, max_steps // 8)  # steps allowed to each settling
    # 1. expansion: surface growth of at most a quarter voxel per stage, at about growth_speed
    h_min = min(p.voxel_size for p in particles)
    r_mean = float(np.mean(radius))
    n_stages = max(4, int(math.ceil((1.0 - s0) * r_mean / (0.25 * h_min))))
    stages = np.linspace(s0, 1.0, n_stages + 1)[1:]
    while v["phase"] == "expand" and v["stage"] < len(stages):
        s = stages[v["stage"]]
        engine = run.engine
        box_ = _Box(engine)
        engine.sync()
        last = s == 1.0
        for b, p in zip(bodies, particles):
            b.particle = p if last else scaled_particle(p, s)
        scene.version += 1
        # the time step grows with the grains (dt_c ~ s^1.5): keep it at the critical one
        scene.dt = min(critical_timestep([b.particle for b in bodies], soft.kn, soft.ks), 50.0 * dt)
        m = max(20, int(math.ceil((1.0 - s0) / n_stages * r_mean / (growth_speed * scene.dt))))
        if v["jammed_at"] is not None:
            # the pack's sides grow by a grain's growth per layer: the walls must keep up
            box_.servo(seating_stress, max(seating_speed, 2.0 * growth_speed * max(nx, ny, nz)), sides=True)
        engine.step(m)
        v["steps"] += m
        # jammed: the walls' mean stress passes the seating stress (one grain poking a wall is not)
        if v["jammed_at"] is None and np.mean([box_.stress(w) for w in [box_.top] + box_.x + box_.y]) > seating_stress:
            v["jammed_at"] = float(s)
        if v["steps"] > max_steps:
            raise ValueError(f"packing needs more than max_steps = {max_steps:,} steps; raise growth_speed or max_steps")
        v["stage"] += 1
        run.tick()
    if v["phase"] == "expand":
        log.debug("expanded in %d steps at mu = %.3g (jammed at scale %s)", v["steps"], v["mu"], v["jammed_at"])
        v["phase"], v["settle"] = "rest", _new_settle()
    # 2. at rest under the seating stress; friction control towards the target
    if v["phase"] == "rest":
        more, v["n_now"] = _settle(_Box(run.engine), v_s, seating_stress, seating_speed, budget, chunk,
                                   sides=True, st=v["settle"], tick=run.tick)
        v["steps"] += more
        log.debug("at rest at mu = %.3g after %d more steps: porosity %.4f", v["mu"], more, v["n_now"])
        v["phase"], v["settle"] = "friction", None
    while v["phase"] == "friction":
        if v["settle"] is None:
            if not (v["n_now"] > porosity + porosity_tolerance and v["mu"] > 0.0 and v["steps"] < max_steps):
                v["phase"], v["k"] = "unload", 1
                break
            v["mu"] = 0.6 * v["mu"] if v["mu"] > 0.05 else 0.0
            run.engine.sync()
            run.engine = Engine(scene, params=_material_params(material, stiffness=ps, friction=v["mu"]),
                                allow_overlap=True, overlap_tolerance=math.inf)
            v["settle"] = _new_settle()
        more, v["n_now"] = _settle(_Box(run.engine), v_s, seating_stress, seating_speed, budget, chunk,
                                   sides=True, st=v["settle"], tick=run.tick)
        v["steps"] += more
        v["settle"] = None
        log.debug("friction %.3g: porosity %.4f after %d more steps", v["mu"], v["n_now"], more)
    # 3.-4. unload to the scaled loads, then the real law
    box_ = _to_real_law(run, v_s, material=material, gravity=gravity, dt=dt, damping=damping, ps=ps,
                        seating_stress=seating_stress, seating_speed=seating_speed, walls_mu=walls_mu,
                        budget=budget, chunk=chunk, sides=True)
    report = _report(box_, "radius_expansion", porosity, v_s, s0, v["steps"], seating_stress, t_start,
                     friction=v["mu"])
    progress.done()
    if abs(report.porosity - porosity) > porosity_tolerance:
        log.warning("packing reached porosity %.3f, not the %.3f asked for: %s", report.porosity, porosity,
                    "the grains jam above it even without friction" if report.porosity > porosity
                    else "the grains do not hold that loose at this packing friction; raise packing_friction")
    return scene, report


def settle_box(scene, *, seating_stress=20.0e3, seating_speed=0.5, packing_stiffness=0.01, packing_damping=0.7,
               max_steps=400_000, walls_mu=None):
    """Seat the top wall on grains given in their places (a labelled image) and let them settle.

    The scene must have its top and bottom walls named and four side walls normal to x
    and y, its grains inside the box and without overlaps (checked: ValueError naming
    the pairs). As phases 2–4 of :func:`pack_box`, with the side walls standing still
    throughout: with the softer contact (``packing_stiffness``; a larger time step) the
    top wall is servo-controlled to ``seating_stress`` (Pa), at most at ``seating_speed``
    (m/s), until the pack is at rest under it; the loads are then lowered to the scaled
    ones and the real contact law takes over. The scene's time step, damping and gravity
    are those of the run that follows. Velocities are zeroed at the end. Returns the
    :class:`PackingReport`.
    """
    from ..mechanics.contact import critical_timestep

    t_start = _time.perf_counter()
    material = scene.material
    dt, damping, gravity = float(scene.dt), float(scene.damping), -float(scene.gravity[2])
    ps = float(packing_stiffness)
    v_s = float(sum(b.particle.volume for b in scene.bodies.values()))
    Engine(scene, params=_material_params(material, walls_mu=walls_mu))  # refuses overlapping grains
    soft = _material_params(material, stiffness=ps)
    scene.dt = min(critical_timestep([b.particle for b in scene.bodies.values()], soft.kn, soft.ks), 50.0 * dt)
    scene.damping = float(packing_damping)
    chunk = 500
    budget = max(10 * chunk, max_steps // 4)
    run = _Packing(Engine(scene, params=soft), dict(phase="unload", k=1, steps=0, settle=None),
                   _Progress(None, 0.0, None))
    steps, _ = _settle(_Box(run.engine), v_s, seating_stress, seating_speed, budget, chunk, sides=False)
    box_ = _to_real_law(run, v_s, material=material, gravity=gravity, dt=dt, damping=damping, ps=ps,
                        seating_stress=seating_stress, seating_speed=seating_speed, walls_mu=walls_mu,
                        budget=budget, chunk=chunk, sides=False)
    return _report(box_, "settling", None, v_s, 1.0, steps + run.vars["steps"], seating_stress, t_start,
                   friction=material.mu)

def _report(box_, method, target, v_s, s0, steps, seating_stress, t_start, *, friction):
    engine = box_.engine
    engine.step(1, want_details=True)
    n_, h, stress, z, zm, ov = box_.state(v_s)
    lx, ly, _ = box_.dims()
    engine.sync()
    scene = engine.scene
    ke = float(scene.kinetic_energy())
    for b in scene.bodies.values():
        b.vel = np.zeros(3)
        b.angvel = np.zeros(3)
    for w in scene.walls.values():
        w.velocity = np.zeros(3)
    report = PackingReport(method=method, target_porosity=target, porosity=n_, void_ratio=n_ / (1.0 - n_),
                           coordination_number=z, mechanical_coordination_number=zm, n_grains=len(scene.bodies),
                           height=h, area=lx * ly, solid_volume=v_s, initial_scale=s0, steps=steps + 1,
                           seating_stress=float(seating_stress), top_stress=stress, max_overlap=ov,
                           kinetic_energy=ke, packing_friction=float(friction),
                           seconds=_time.perf_counter() - t_start)
    scene.info["packing"] = report
    log.info("packed: %s", report.summary())
    return report
