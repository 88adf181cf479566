"""A host-independent scene: image-based bodies, plane walls, one material, gravity, time step, damping.

Contract: a :class:`Scene` is plain data in SI units; it runs nothing. The standalone
engine (:mod:`idem_yade.mechanics.integrator`) and the YADE host read it the same way.

- Bodies and walls draw their ids from **one** counter: an id names exactly one body or
  one wall and is never reused after removal (like YADE's body ids).
- A body's state is the world placement of an :class:`~idem_yade.particles.particle.ImageParticle`:
  ``world = pos + R(quat) @ body`` with ``quat = (w, x, y, z)`` unit, body → world
  (body frame = the particle's principal frame); ``vel`` of the centroid and ``angvel``
  in the **world** frame.
- A wall is a plane through ``point`` with unit ``normal`` pointing to the side where
  the grains are; a node behind it (``(p - point) · normal < 0``) penetrates by that
  depth. It moves at a prescribed ``velocity`` (which a host may change during a run,
  e.g. a servo, :mod:`idem_yade.mechanics.servo`) and is never pushed back.
- The scene names its loading walls explicitly: :attr:`Scene.top_wall` (the wall that
  loads the grains) and :attr:`Scene.bottom_wall` (the base that carries them), set by
  ``add_wall(..., role="top")`` or :meth:`Scene.set_loading_walls`; hosts read them
  instead of guessing from the order of the walls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..particles.frames import check_quat, quat_to_matrix
from ..particles.particle import ImageParticle

__all__ = ["Material", "Wall", "Body", "Scene"]


def _finite_positive(name, value, *, allow_zero=False):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        raise ValueError(f"{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


def _vec3(name, value):
    a = np.array(value, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must be a 3-vector, got {np.shape(value)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


@dataclass(frozen=True)
class Material:
    """Material of the grains (paper Table 1 defaults).

    Attributes
    ----------
    density : float
        kg/m³ (2650).
    kn, ks : float
        Normal and tangential stiffness K, N/m (7e6). With ``stiffness="per_area"``
        (default) the stiffness of a surface node whose share of the surface is the
        reference area (:data:`idem_yade.mechanics.contact.REFERENCE_NODE_AREA`, a node
        at 2-voxel spacing on a 48-voxel, 0.75 mm grain), each node scaled by its own
        area, so the contact law does not depend on the node spacing; with
        ``"per_node"`` every penetrating node has K (the paper's literal law). A contact
        of n penetrating nodes is n springs in parallel, so its stiffness grows with the
        overlap (:class:`idem_yade.mechanics.contact.ContactParams`).
    mu : float
        Coulomb friction coefficient between grains, and between grains and walls unless
        ``mu_wall`` is given (0.4).
    strength : float
        Reference breakage strength σ_B of a grain of diameter ``reference_diameter``, Pa
        (100 MPa).
    weibull_modulus : float
        Weibull modulus m of the size effect (Eq. 16), 3.
    reference_diameter : float
        Diameter at which ``strength`` applies, m (0.75 mm).
    mu_wall : float or None
        Coulomb friction coefficient between grains and walls (>= 0); None → ``mu``.
    stiffness : {"per_area", "per_node"}
        How a node's stiffness follows from ``kn``/``ks`` (see there).
    """

    density: float = 2650.0
    kn: float = 7.0e6
    ks: float = 7.0e6
    mu: float = 0.4
    strength: float = 100.0e6
    weibull_modulus: float = 3.0
    reference_diameter: float = 0.75e-3
    mu_wall: float | None = None
    stiffness: str = "per_area"

    def __post_init__(self):
        _finite_positive("density", self.density)
        _finite_positive("kn", self.kn)
        _finite_positive("ks", self.ks, allow_zero=True)
        _finite_positive("mu", self.mu, allow_zero=True)
        _finite_positive("strength", self.strength)
        _finite_positive("weibull_modulus", self.weibull_modulus)
        _finite_positive("reference_diameter", self.reference_diameter)
        if self.mu_wall is not None:
            _finite_positive("mu_wall", self.mu_wall, allow_zero=True)
        if self.stiffness not in ("per_area", "per_node"):
            raise ValueError(f"stiffness must be 'per_area' or 'per_node', got {self.stiffness!r}")


class Wall:
    """An infinite plane wall (see the module docstring for the sign convention).

    Attributes
    ----------
    id : int
    point : (3,) float
        A point of the plane at the current time, m.
    normal : (3,) float
        Unit normal pointing to the grains' side (fixed).
    velocity : (3,) float
        Constant prescribed velocity, m/s; the wall moves ``point += velocity * dt``.
    """

    __slots__ = ("id", "point", "normal", "velocity", "initial_point")

    def __init__(self, id, point, normal, velocity=(0.0, 0.0, 0.0)):
        self.id = int(id)
        self.point = _vec3("wall point", point)
        n = _vec3("wall normal", normal)
        norm = float(np.linalg.norm(n))
        if norm == 0.0:
            raise ValueError("wall normal must be non-zero")
        self.normal = n / norm
        self.velocity = _vec3("wall velocity", velocity)
        self.initial_point = self.point.copy()

    @property
    def displacement(self):
        """(3,) displacement of the wall since it was created, m."""
        return self.point - self.initial_point

    def __repr__(self):
        return f"Wall(id={self.id}, point={self.point.tolist()}, normal={self.normal.tolist()}, velocity={self.velocity.tolist()})"


class Body:
    """One rigid image-based grain placed in the world.

    Attributes
    ----------
    id : int
        Stable id, never reused.
    particle : ImageParticle
        Shape, mass properties and surface nodes (body frame = its principal frame).
    pos : (3,) float
        World position of the centroid, m.
    quat : (4,) float
        Orientation (w, x, y, z), body → world.
    vel : (3,) float
        Centroid velocity, m/s.
    angvel : (3,) float
        Angular velocity in the world frame, rad/s. Setting it discards ``angmom``.
    angmom : (3,) float or None
        World angular momentum, kg·m²/s, kept by the integrators (YADE's ``state.angMom``);
        None means "derive it from ``angvel``".
    force, torque : (3,) float
        Constant external force (N) and torque about the centroid (N·m) applied every
        step, on top of contacts and gravity (default zero).
    fixed : bool
        A fixed body keeps its velocity (it is moved kinematically, not by forces).
    meta : dict
        Free metadata: ``parent``, ``generation``, ``strength``, ... (breakage uses it).
    """

    __slots__ = ("id", "particle", "pos", "quat", "vel", "_angvel", "angmom", "force", "torque", "fixed", "meta")

    def __init__(
        self,
        id,
        particle,
        pos=(0.0, 0.0, 0.0),
        quat=(1.0, 0.0, 0.0, 0.0),
        vel=(0.0, 0.0, 0.0),
        angvel=(0.0, 0.0, 0.0),
        *,
        force=(0.0, 0.0, 0.0),
        torque=(0.0, 0.0, 0.0),
        fixed=False,
        meta=None,
    ):
        if not isinstance(particle, ImageParticle):
            raise TypeError(f"particle must be an ImageParticle, got {type(particle).__name__}")
        if not (math.isfinite(particle.mass) and particle.mass > 0.0):
            raise ValueError(f"body {id}: particle mass must be positive, got {particle.mass!r}")
        if not np.all(particle.inertia > 0.0):
            raise ValueError(f"body {id}: principal inertia must be positive, got {particle.inertia.tolist()}")
        self.id = int(id)
        self.particle = particle
        self.pos = _vec3(f"body {id} pos", pos)
        self.quat = check_quat(np.array(quat, dtype=np.float64).reshape(-1), name=f"body {id} quat").copy()
        self.quat /= np.linalg.norm(self.quat)
        self.vel = _vec3(f"body {id} vel", vel)
        self._angvel = _vec3(f"body {id} angvel", angvel)
        self.angmom = None
        self.force = _vec3(f"body {id} force", force)
        self.torque = _vec3(f"body {id} torque", torque)
        self.fixed = bool(fixed)
        self.meta = {} if meta is None else dict(meta)

    @property
    def angvel(self):
        return self._angvel

    @angvel.setter
    def angvel(self, value):
        self._angvel = _vec3(f"body {self.id} angvel", value)
        self.angmom = None

    @property
    def mass(self):
        return self.particle.mass

    @property
    def rotation(self):
        """(3, 3) body → world rotation matrix."""
        return quat_to_matrix(self.quat)

    def angular_momentum(self):
        """(3,) world angular momentum about the centroid, kg·m²/s (``angmom`` if kept, else from ``angvel``)."""
        if self.angmom is not None:
            return self.angmom.copy()
        r = self.rotation
        return r @ (self.particle.inertia * (r.T @ self._angvel))

    def kinetic_energy(self):
        """Translational + rotational kinetic energy, J (from ``vel`` and ``angvel``)."""
        r = self.rotation
        wb = r.T @ self._angvel
        return 0.5 * self.mass * float(self.vel @ self.vel) + 0.5 * float(wb @ (self.particle.inertia * wb))

    def nodes_world(self):
        """(N, 3) surface nodes in the world frame, m."""
        return self.pos + self.particle.nodes @ self.rotation.T

    def __repr__(self):
        return f"Body(id={self.id}, pos={self.pos.tolist()}, particle={self.particle!r})"


class Scene:
    """Bodies, walls, material, gravity, time step and damping of one simulation.

    Parameters
    ----------
    material : Material
        The grains' material; contact stiffness and friction are scene-wide.
    gravity : (3,) float
        m/s² (default zero).
    dt : float
        Time step, s (paper: 1e-9): the upper bound of the step with
        ``dt_mode="adaptive"``, the step itself with ``"fixed"``
        (:mod:`idem_yade.mechanics.timestep`).
    damping : float
        YADE's local (non-viscous) damping coefficient λ in [0, 1) (YADE's default 0.2).
    dt_mode : {"adaptive", "fixed"}
        ``"adaptive"``: never above ``dt_safety`` times the critical step of the bodies in
        contact; ``"fixed"``: ``dt`` throughout, refused before the run if above the
        stable step.
    dt_safety : float
        In (0, 1]: the fraction of the critical step (0.7).

    Attributes
    ----------
    top_wall, bottom_wall : int or None
        Ids of the loading wall and of the base (None: not named; hosts then fall back
        to the second and first wall in id order).
    info : dict
        Free metadata on how the scene was made (e.g. ``info["packing"]``, the
        :class:`~idem_yade.experiments.packing.PackingReport` of a packed scene).
    """

    def __init__(self, *, material=None, gravity=(0.0, 0.0, 0.0), dt=1.0e-9, damping=0.2, dt_mode="adaptive",
                 dt_safety=0.7):
        self.material = Material() if material is None else material
        if not isinstance(self.material, Material):
            raise TypeError(f"material must be a Material, got {type(self.material).__name__}")
        self.gravity = _vec3("gravity", gravity)
        self.dt = _finite_positive("dt", dt)
        d = float(damping)
        if not (math.isfinite(d) and 0.0 <= d < 1.0):
            raise ValueError(f"damping must be in [0, 1), got {damping!r}")
        self.damping = d
        from .timestep import TimeStep

        TimeStep(self.dt, mode=dt_mode, safety=dt_safety)  # checks both
        self.dt_mode = dt_mode
        self.dt_safety = float(dt_safety)
        self.bodies = {}
        self.walls = {}
        self.time = 0.0
        self.step = 0
        self.version = 0  # incremented on every add/remove (engines repack on change)
        self._next_id = 0
        self._retired = set()  # ids of removed bodies and walls
        self.top_wall = None
        self.bottom_wall = None
        self.info = {}

    # ------------------------------------------------------------------ state (checkpoints)
    def get_state(self):
        """The scene as plain values (copies), for a checkpoint: bodies and walls in order, time, step, rules.

        Bodies: particle, pose, velocities, angular momentum, external force and torque,
        fixed flag and meta; walls: point, normal, velocity, initial point; the time,
        step, time step (the upper bound or fixed step, with its mode and safety
        fraction), damping, gravity, material, id counter, retired ids and named walls.
        An engine's live arrays are in its own state: sync them into the scene first.
        """
        bodies = [dict(id=b.id, particle=b.particle, pos=b.pos.copy(), quat=b.quat.copy(), vel=b.vel.copy(),
                       angvel=b.angvel.copy(), angmom=None if b.angmom is None else b.angmom.copy(),
                       force=b.force.copy(), torque=b.torque.copy(), fixed=bool(b.fixed), meta=dict(b.meta))
                  for b in self.bodies.values()]
        walls = [dict(id=w.id, point=w.point.copy(), normal=w.normal.copy(), velocity=w.velocity.copy(),
                      initial_point=w.initial_point.copy()) for w in self.walls.values()]
        return {
            "step": int(self.step), "time": float(self.time), "dt": float(self.dt), "bodies": bodies, "walls": walls,
            "scene": {"gravity": self.gravity.copy(), "damping": float(self.damping), "material": self.material,
                      "dt_mode": self.dt_mode, "dt_safety": float(self.dt_safety),
                      "next_id": int(self._next_id), "retired": set(self._retired),
                      "named_walls": (self.top_wall, self.bottom_wall)},
        }

    @classmethod
    def from_state(cls, state):
        """The scene of :meth:`get_state`'s values, bit for bit (the same ids, order, poses and counters)."""
        sc = state["scene"]
        scene = cls(material=sc["material"], gravity=sc["gravity"], dt=state["dt"], damping=sc["damping"],
                    dt_mode=sc["dt_mode"], dt_safety=sc["dt_safety"])
        for w in state["walls"]:
            wall = scene.add_wall(w["point"], w["normal"], w["velocity"], id=w["id"])
            wall.normal = np.array(w["normal"], dtype=np.float64)
            wall.initial_point = np.array(w["initial_point"], dtype=np.float64)
        for b in state["bodies"]:
            body = scene.add_body(b["particle"], b["pos"], b["quat"], b["vel"], b["angvel"], id=b["id"],
                                  force=b["force"], torque=b["torque"], fixed=b["fixed"], meta=b["meta"])
            body.quat = np.array(b["quat"], dtype=np.float64)  # as saved, not normalised again
            body.angmom = None if b["angmom"] is None else np.array(b["angmom"], dtype=np.float64)
        # bodies and walls in the saved order (ids were drawn from one counter, in that order)
        scene.bodies = {b["id"]: scene.bodies[b["id"]] for b in state["bodies"]}
        scene.walls = {w["id"]: scene.walls[w["id"]] for w in state["walls"]}
        scene.time = float(state["time"])
        scene.step = int(state["step"])
        scene._next_id = int(sc["next_id"])
        scene._retired = set(sc["retired"])
        top, bottom = sc.get("named_walls", (None, None))  # (checkpoints from before the scene kept them: none)
        scene.set_loading_walls(top=top, bottom=bottom)
        return scene

    # ------------------------------------------------------------------ ids
    def _new_id(self, id):
        if id is None:
            id = self._next_id
        else:
            id = int(id)
            if id < 0:
                raise ValueError(f"ids must be >= 0, got {id}")
            if id in self.bodies or id in self.walls or id in self._retired:
                raise ValueError(f"id {id} is already used (ids are never reused)")
        self._next_id = max(self._next_id, id + 1)
        return id

    # ------------------------------------------------------------------ bodies
    def add_body(self, particle, pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0),
                 angvel=(0.0, 0.0, 0.0), *, id=None, **kwargs):
        """Add a grain; returns its :class:`Body` (keyword arguments as :class:`Body`)."""
        body = Body(self._new_id(id), particle, pos, quat, vel, angvel, **kwargs)
        self.bodies[body.id] = body
        self.version += 1
        return body

    def remove_body(self, id):
        """Remove body ``id`` and return it; its id is never reused."""
        try:
            body = self.bodies.pop(int(id))
            self._retired.add(body.id)
        except KeyError:
            raise KeyError(f"no body with id {id}") from None
        self.version += 1
        return body

    def replace_body(self, id, particles_and_states):
        """Remove body ``id`` and add new bodies in its place (breakage).

        ``particles_and_states`` is a sequence of dicts with the keyword arguments of
        :meth:`add_body` (``particle``, ``pos``, ``quat``, ``vel``, ``angvel``, ``meta``...).
        Returns the list of new bodies.
        """
        self.remove_body(id)
        return [self.add_body(**kw) for kw in particles_and_states]

    # ------------------------------------------------------------------ walls
    def add_wall(self, point, normal, velocity=(0.0, 0.0, 0.0), *, id=None, role=None):
        """Add a plane wall (normal towards the grains); returns its :class:`Wall`.

        ``role="top"`` names it the loading wall (:attr:`top_wall`), ``role="bottom"``
        the base (:attr:`bottom_wall`); None (default) neither.
        """
        if role not in (None, "top", "bottom"):
            raise ValueError(f"wall role must be None, 'top' or 'bottom', got {role!r}")
        wall = Wall(self._new_id(id), point, normal, velocity)
        self.walls[wall.id] = wall
        if role is not None:
            setattr(self, f"{role}_wall", wall.id)
        self.version += 1
        return wall

    def set_loading_walls(self, top=None, bottom=None):
        """Name the loading wall (``top``) and the base (``bottom``) by wall id (None leaves one unchanged)."""
        for role, wid in (("top", top), ("bottom", bottom)):
            if wid is None:
                continue
            if int(wid) not in self.walls:
                raise ValueError(f"{role} wall {wid!r} is not a wall of this scene (walls: {sorted(self.walls)})")
            setattr(self, f"{role}_wall", int(wid))

    def loading_walls(self):
        """``(top, bottom)`` wall ids: the named ones, else the second and first wall in id order (or None)."""
        walls = sorted(self.walls)
        top = self.top_wall if self.top_wall is not None else (walls[1] if len(walls) > 1 else None)
        bottom = self.bottom_wall if self.bottom_wall is not None else (walls[0] if walls else None)
        return top, bottom

    def remove_wall(self, id):
        try:
            wall = self.walls.pop(int(id))
            self._retired.add(wall.id)
        except KeyError:
            raise KeyError(f"no wall with id {id}") from None
        if self.top_wall == wall.id:
            self.top_wall = None
        if self.bottom_wall == wall.id:
            self.bottom_wall = None
        self.version += 1
        return wall

    # ------------------------------------------------------------------ summaries
    def kinetic_energy(self):
        """Total kinetic energy of the bodies, J."""
        return sum(b.kinetic_energy() for b in self.bodies.values())

    def momentum(self):
        """(3,) total linear momentum, kg·m/s."""
        p = np.zeros(3)
        for b in self.bodies.values():
            p += b.mass * b.vel
        return p

    def __repr__(self):
        return (
            f"Scene({len(self.bodies)} bodies, {len(self.walls)} walls, dt={self.dt:.3g} s ({self.dt_mode}), "
            f"damping={self.damping}, gravity={self.gravity.tolist()})"
        )
