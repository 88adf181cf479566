"""The standalone engine: contacts + a Newton–Euler integrator for a :class:`~idem_yade.mechanics.scene.Scene`, without YADE.

Contract: :class:`Engine` advances a scene with the same step as YADE's
``NewtonIntegrator`` (2023.02a, ``exactAsphericalRot=True``, ``dampGravity=True``), so
the two hosts give the same trajectories:

1. forces and torques at step n from positions/orientations at n and the mid-step
   velocities n − ½ (:meth:`ContactModel.compute <idem_yade.mechanics.contact.ContactModel.compute>`),
   plus gravity and each body's constant external force/torque;
2. translation (leapfrog): ``a = F/m + g``, then YADE's local damping per component
   ``a_i ← a_i (1 − λ sign(a_i (v_i + ½ dt a_i)))``, ``v += a dt``, ``x += v dt``;
3. rotation (aspherical, in the principal frame, angular-momentum based — Fincham 1992
   as in YADE's ``leapfrogAsphericalRotate``): torque damped per component
   ``T_i ← T_i (1 − λ sign(T_i ω_i))``, ``L_{n+½} = L_{n−½} + T dt``, the quaternion
   advanced with the body-frame angular velocity ``I⁻¹ Rᵀ L`` at n and at n + ½,
   ``ω = R_{n+1} I⁻¹ R_nᵀ L_{n+½}``; a free body keeps ``L`` exactly;
4. walls move ``point += velocity dt`` (a servo-controlled wall first gets its velocity
   for this step from the force it received, :mod:`idem_yade.mechanics.servo`); the work
   each wall did on the grains is summed (:attr:`Engine.wall_work`); ``time += dt``.

The step ``dt`` follows :mod:`idem_yade.mechanics.timestep`: with the scene's
``dt_mode="adaptive"`` each step integrates with ``min(scene.dt, safety × dt_c)``,
``dt_c`` the critical step of the bodies in contact that the contact step of 1. just
reported; the contact step itself uses the step that brought the bodies where they are
(the previous one) for its tangential increment. YADE's host does the same with
``O.dt``.

The integrator is one numba kernel (:func:`integrate`) with a plain-numpy reference
(:func:`integrate_numpy`). It also sums the work of the step (:data:`WORK_TERMS`, J):
the energy dissipated by the local damping, ``λ Σ_i s_i m a_i v̄_i dt`` over the
translational components (``s_i`` the sign of step 2, ``v̄`` the mean of the velocities
before and after) and ``λ Σ_i |T_i ω_i| dt`` over the rotational ones (YADE's
``λ Σ |F_k| |v_k|``); the work of gravity, ``Σ m g · v̄ dt``; and the work of the walls
and of fixed bodies on the grains, ``-Σ F_received · v dt``.
"""

from __future__ import annotations

import logging
import math
import sys
import time as _time

import numba
import numpy as np

from ._contact_kernel import F_DISSIPATION, F_DT_CRIT, F_RATIO, N_FPAR
from .contact import ContactModel, ContactParams
from ..particles.frames import quat_to_matrix
from .scene import Scene
from .servo import WallServo, servo_speed
from .timestep import TimeStep, land_on, may_land, reached

__all__ = ["Engine", "integrate", "integrate_numpy", "WORK_TERMS", "RATIO_STOP", "step_work", "damping_work"]

#: Slots of the work accumulator of :func:`integrate` (J): local-damping dissipation,
#: work of gravity, work of walls and fixed bodies on the grains.
WORK_TERMS = ("damping", "gravity_work", "wall_work")

#: A watched criterion ratio (:meth:`ContactModel.watch <idem_yade.mechanics.contact.ContactModel.watch>`)
#: at or above this stops :meth:`Engine.step` (and the YADE host's run) after the step: 1
#: less a margin for the round-off between the kernel's sums and the breakage check's.
RATIO_STOP = 1.0 - 1e-9

log = logging.getLogger(__name__)

#: A quaternion whose norm is within this of 1 is unit to round-off and kept as it is by a repack
#: (:func:`_unit_rows`); the integrator's own are within a few ulp (≈ 4e-16).
UNIT_QUAT_TOL = 1e-12


def _unit_rows(quat):
    """(B, 4) orientations normalised, the rows already unit to :data:`UNIT_QUAT_TOL` kept bit for bit.

    Strategy: every repack (a breakage, a callback) reads the engine's own quaternions back
    from the scene; dividing them by their norm again would change their last bits there,
    and the YADE host, which keeps its rows as they are across a breakage, would part from
    this engine at the first one (issue 27's oedometer comparison: 1e-16 in two grains'
    orientations at the breakage step, 1e-7 in the forces 1,500 steps on). A row farther
    from unit (set from outside) is normalised; the kernel normalises every row it steps.
    """
    n = np.linalg.norm(quat, axis=1, keepdims=True)
    return np.where(np.abs(n - 1.0) <= UNIT_QUAT_TOL, quat, quat / n)


# =======================================================================================
# integrator kernel (YADE NewtonIntegrator, 2023.02a)
# =======================================================================================


@numba.njit(cache=True, inline="always")
def _sign(x):
    # YADE's math::sign: -1, 0 or +1
    return (x > 0.0) - (x < 0.0)


@numba.njit(cache=True)
def _integrate_kernel(pos, quat, vel, angvel, angmom, inv_mass, inertia, fixed, force, torque, gravity, damping, dt,
                      wall_force, wall_vel, work):
    nb = pos.shape[0]
    for w in range(wall_force.shape[0]):
        work[2] -= dt * (wall_force[w, 0] * wall_vel[w, 0] + wall_force[w, 1] * wall_vel[w, 1]
                         + wall_force[w, 2] * wall_vel[w, 2])
    for b in range(nb):
        if fixed[b]:
            # a kinematic body works on the grains as a wall does
            work[2] -= dt * (force[b, 0] * vel[b, 0] + force[b, 1] * vel[b, 1] + force[b, 2] * vel[b, 2])
            # kinematic: moves with its velocity, turns with its angular velocity (spherical rotation)
            for k in range(3):
                pos[b, k] += dt * vel[b, k]
            wx = angvel[b, 0]
            wy = angvel[b, 1]
            wz = angvel[b, 2]
            ang = math.sqrt(wx * wx + wy * wy + wz * wz)
            if ang > 0.0:
                s = math.sin(0.5 * ang * dt) / ang
                rw = math.cos(0.5 * ang * dt)
                rx = s * wx
                ry = s * wy
                rz = s * wz
                qw, qx, qy, qz = quat[b, 0], quat[b, 1], quat[b, 2], quat[b, 3]
                quat[b, 0] = rw * qw - rx * qx - ry * qy - rz * qz
                quat[b, 1] = rw * qx + rx * qw + ry * qz - rz * qy
                quat[b, 2] = rw * qy - rx * qz + ry * qw + rz * qx
                quat[b, 3] = rw * qz + rx * qy - ry * qx + rz * qw
            qn = math.sqrt(quat[b, 0] ** 2 + quat[b, 1] ** 2 + quat[b, 2] ** 2 + quat[b, 3] ** 2)
            for k in range(4):
                quat[b, k] /= qn
            continue
        # translation: a = F/m + g (gravity damped, dampGravity=True), cundallDamp2nd, leapfrog
        m = 1.0 / inv_mass[b]
        for k in range(3):
            a = force[b, k] * inv_mass[b] + gravity[k]
            s = _sign(a * (vel[b, k] + 0.5 * dt * a))
            ad = a * (1.0 - damping * s)
            vbar = vel[b, k] + 0.5 * dt * ad
            work[0] += damping * s * m * a * vbar * dt
            work[1] += m * gravity[k] * vbar * dt
            vel[b, k] += dt * ad
            pos[b, k] += dt * vel[b, k]
        # rotation: torque damped with cundallDamp1st, then leapfrogAsphericalRotate (Fincham 1992)
        mx = torque[b, 0] * (1.0 - damping * _sign(torque[b, 0] * angvel[b, 0]))
        my = torque[b, 1] * (1.0 - damping * _sign(torque[b, 1] * angvel[b, 1]))
        mz = torque[b, 2] * (1.0 - damping * _sign(torque[b, 2] * angvel[b, 2]))
        work[0] += damping * dt * (abs(torque[b, 0] * angvel[b, 0]) + abs(torque[b, 1] * angvel[b, 1])
                                   + abs(torque[b, 2] * angvel[b, 2]))
        qw, qx, qy, qz = quat[b, 0], quat[b, 1], quat[b, 2], quat[b, 3]
        # A = R(q)^T: world -> body
        r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
        r01 = 2.0 * (qx * qy - qw * qz)
        r02 = 2.0 * (qx * qz + qw * qy)
        r10 = 2.0 * (qx * qy + qw * qz)
        r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
        r12 = 2.0 * (qy * qz - qw * qx)
        r20 = 2.0 * (qx * qz - qw * qy)
        r21 = 2.0 * (qy * qz + qw * qx)
        r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
        lx = angmom[b, 0] + 0.5 * dt * mx
        ly = angmom[b, 1] + 0.5 * dt * my
        lz = angmom[b, 2] + 0.5 * dt * mz
        w0 = (r00 * lx + r10 * ly + r20 * lz) / inertia[b, 0]
        w1 = (r01 * lx + r11 * ly + r21 * lz) / inertia[b, 1]
        w2 = (r02 * lx + r12 * ly + r22 * lz) / inertia[b, 2]
        # DotQ(w, q) = q ⊗ (0, w) / 2 ; Q_half = q + dt/2 DotQ
        hw = qw + 0.25 * dt * (-qx * w0 - qy * w1 - qz * w2)
        hx = qx + 0.25 * dt * (qw * w0 - qz * w1 + qy * w2)
        hy = qy + 0.25 * dt * (qz * w0 + qw * w1 - qx * w2)
        hz = qz + 0.25 * dt * (-qy * w0 + qx * w1 + qw * w2)
        angmom[b, 0] += dt * mx
        angmom[b, 1] += dt * my
        angmom[b, 2] += dt * mz
        lx = angmom[b, 0]
        ly = angmom[b, 1]
        lz = angmom[b, 2]
        w0 = (r00 * lx + r10 * ly + r20 * lz) / inertia[b, 0]
        w1 = (r01 * lx + r11 * ly + r21 * lz) / inertia[b, 1]
        w2 = (r02 * lx + r12 * ly + r22 * lz) / inertia[b, 2]
        nw = qw + 0.5 * dt * (-hx * w0 - hy * w1 - hz * w2)
        nx = qx + 0.5 * dt * (hw * w0 - hz * w1 + hy * w2)
        ny = qy + 0.5 * dt * (hz * w0 + hw * w1 - hx * w2)
        nz = qz + 0.5 * dt * (-hy * w0 + hx * w1 + hw * w2)
        # angVel = ori * angVel_b_half, with Eigen's formula on the not yet normalised ori
        ux = 2.0 * (ny * w2 - nz * w1)
        uy = 2.0 * (nz * w0 - nx * w2)
        uz = 2.0 * (nx * w1 - ny * w0)
        angvel[b, 0] = w0 + nw * ux + (ny * uz - nz * uy)
        angvel[b, 1] = w1 + nw * uy + (nz * ux - nx * uz)
        angvel[b, 2] = w2 + nw * uz + (nx * uy - ny * ux)
        qn = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        quat[b, 0] = nw / qn
        quat[b, 1] = nx / qn
        quat[b, 2] = ny / qn
        quat[b, 3] = nz / qn


def integrate(pos, quat, vel, angvel, angmom, inv_mass, inertia, fixed, force, torque, gravity, damping, dt, *,
              wall_force=None, wall_vel=None, work=None):
    """One integration step in place (numba kernel); see the module docstring.

    Parameters
    ----------
    pos, vel, angvel, angmom : (B, 3) float64, C-contiguous, updated in place
        Positions (m), velocities (m/s, n − ½ → n + ½), world angular velocities
        (rad/s) and world angular momenta (kg·m²/s).
    quat : (B, 4) float64, updated in place
    inv_mass : (B,) float
        1 / mass, 1/kg.
    inertia : (B, 3) float
        Principal moments, kg·m².
    fixed : (B,) bool
        Fixed bodies move with their velocity and turn with their angular velocity.
    force, torque : (B, 3) float
        Total force without gravity (N) and torque about the centroid (N·m) at step n.
    gravity : (3,) float
    damping : float
        YADE's local damping λ.
    dt : float
    wall_force, wall_vel : (W, 3) float or None, keyword-only
        Force each wall received at step n (N) and its velocity (m/s), for the walls' work.
    work : (3,) float64 or None, keyword-only
        Accumulator of :data:`WORK_TERMS` (J), added to in place.
    """
    z = np.zeros((0, 3))
    _integrate_kernel(pos, quat, vel, angvel, angmom, inv_mass, inertia, fixed, force, torque,
                      np.asarray(gravity, dtype=np.float64), float(damping), float(dt),
                      z if wall_force is None else np.ascontiguousarray(wall_force, dtype=np.float64),
                      z if wall_vel is None else np.ascontiguousarray(wall_vel, dtype=np.float64),
                      np.zeros(3) if work is None else work)


@numba.njit(cache=True)
def _work_kernel(force, torque, vel, angvel, inv_mass, gravity, damping, dt, wall_force, wall_vel, work):
    """The work sums of one step of ``_integrate_kernel`` for free bodies, without integrating."""
    for w in range(wall_force.shape[0]):
        work[2] -= dt * (wall_force[w, 0] * wall_vel[w, 0] + wall_force[w, 1] * wall_vel[w, 1]
                         + wall_force[w, 2] * wall_vel[w, 2])
    for b in range(force.shape[0]):
        m = 1.0 / inv_mass[b]
        for k in range(3):
            a = force[b, k] * inv_mass[b] + gravity[k]
            s = _sign(a * (vel[b, k] + 0.5 * dt * a))
            vbar = vel[b, k] + 0.5 * dt * a * (1.0 - damping * s)
            work[0] += damping * s * m * a * vbar * dt
            work[1] += m * gravity[k] * vbar * dt
            work[0] += damping * dt * abs(torque[b, k] * angvel[b, k])


def step_work(force, torque, vel, angvel, inv_mass, gravity, damping, dt, wall_force, wall_vel, work):
    """Add the work of one step to ``work`` (:data:`WORK_TERMS`, J), without integrating (numba).

    For a host whose own integrator does the step with the same local damping (the YADE
    host: ``NewtonIntegrator``); the same sums as :func:`integrate`, for free bodies.
    Arrays are float64 and C-contiguous: ``force``, ``torque``, ``vel`` (before the
    step), ``angvel`` (B, 3); ``inv_mass`` (B,); ``gravity`` (3,); ``wall_force``,
    ``wall_vel`` (W, 3); ``work`` (3,), added to in place. :func:`damping_work` is its
    plain-numpy reference.
    """
    _work_kernel(force, torque, vel, angvel, inv_mass, gravity, float(damping), float(dt), wall_force, wall_vel, work)


def damping_work(force, torque, vel, angvel, inv_mass, fixed, gravity, damping, dt, *, wall_force=None,
                 wall_vel=None, work=None):
    """The work terms of one step of :func:`integrate`, without integrating (plain numpy).

    The reference of the kernels' sums (:func:`integrate`, :func:`step_work`).
    Arguments as :func:`integrate`, with the velocities before the step.

    Returns
    -------
    (3,) float64
        ``work`` (a new array if None) after adding the step's :data:`WORK_TERMS`, J.
    """
    work = np.zeros(3) if work is None else work
    fixed = np.asarray(fixed, dtype=bool)
    free = ~fixed
    g = np.asarray(gravity, dtype=np.float64)
    m = 1.0 / np.asarray(inv_mass, dtype=np.float64)[free]
    v = np.asarray(vel)[free]
    a = np.asarray(force)[free] * np.asarray(inv_mass)[free, None] + g
    s = np.sign(a * (v + 0.5 * dt * a))
    vbar = v + 0.5 * dt * a * (1.0 - damping * s)
    t = np.asarray(torque)[free]
    w = np.asarray(angvel)[free]
    work[0] += damping * dt * (float(np.sum(s * m[:, None] * a * vbar)) + float(np.sum(np.abs(t * w))))
    work[1] += dt * float(np.sum(m[:, None] * g * vbar))
    wall = 0.0
    if wall_force is not None and len(wall_force):
        wall -= float(np.sum(np.asarray(wall_force) * np.asarray(wall_vel)))
    if np.any(fixed):
        wall -= float(np.sum(np.asarray(force)[fixed] * np.asarray(vel)[fixed]))
    work[2] += dt * wall
    return work


def _dotq(w, q):
    """YADE's DotQ: q ⊗ (0, w) / 2 for body-frame angular velocities ``w`` (B, 3)."""
    from ..particles.frames import quat_multiply

    return 0.5 * quat_multiply(q, np.concatenate([np.zeros((w.shape[0], 1)), w], axis=1))


def integrate_numpy(pos, quat, vel, angvel, angmom, inv_mass, inertia, fixed, force, torque, gravity, damping, dt, *,
                    wall_force=None, wall_vel=None, work=None):
    """Plain-numpy reference of :func:`integrate` (same arguments, same effect)."""
    from ..particles.frames import quat_from_axis_angle, quat_multiply

    if work is not None:
        damping_work(force, torque, vel, angvel, inv_mass, fixed, gravity, damping, dt, wall_force=wall_force,
                     wall_vel=wall_vel, work=work)
    gravity = np.asarray(gravity, dtype=np.float64)
    free = ~np.asarray(fixed, dtype=bool)
    f = np.asarray(force)[free]
    a = f * np.asarray(inv_mass)[free, None] + gravity
    a = a * (1.0 - damping * np.sign(a * (vel[free] + 0.5 * dt * a)))
    vel[free] += dt * a
    pos[free] += dt * vel[free]
    m = np.asarray(torque)[free]
    m = m * (1.0 - damping * np.sign(m * angvel[free]))
    q = quat[free]
    amat = np.transpose(quat_to_matrix(q), (0, 2, 1))
    inert = np.asarray(inertia)[free]
    l_n = angmom[free] + 0.5 * dt * m
    w_n = np.einsum("bij,bj->bi", amat, l_n) / inert
    q_half = q + 0.5 * dt * _dotq(w_n, q)
    angmom[free] += dt * m
    w_half = np.einsum("bij,bj->bi", amat, angmom[free]) / inert
    q_new = q + dt * _dotq(w_half, q_half)
    # Eigen's q * v on the not yet normalised q: v + w uv + qv × uv, uv = 2 qv × v
    uv = 2.0 * np.cross(q_new[:, 1:], w_half)
    angvel[free] = w_half + q_new[:, :1] * uv + np.cross(q_new[:, 1:], uv)
    quat[free] = q_new / np.linalg.norm(q_new, axis=1, keepdims=True)
    fx = ~free
    if np.any(fx):
        pos[fx] += dt * vel[fx]
        w = angvel[fx]
        ang = np.linalg.norm(w, axis=1)
        moving = ang > 0.0
        if np.any(moving):
            rq = quat_from_axis_angle(w[moving], ang[moving] * dt)
            qf = quat[fx]
            qf[moving] = quat_multiply(rq, qf[moving])
            quat[fx] = qf / np.linalg.norm(qf, axis=1, keepdims=True)


# =======================================================================================
# the engine
# =======================================================================================


class Engine:
    """Runs a :class:`Scene` with the standalone integrator.

    Parameters
    ----------
    scene : Scene
    params : ContactParams, optional
        Contact law; default from ``scene.material`` (kn, ks, mu, mu_wall, stiffness).
    allow_large_dt : bool
        With ``scene.dt_mode == "fixed"``: run even if ``scene.dt`` exceeds the stable
        time step (otherwise ValueError giving both numbers,
        :meth:`TimeStep.check_start <idem_yade.mechanics.timestep.TimeStep.check_start>`).
        Checked again whenever bodies change during a run (small fragments lower it);
        then it only logs a warning, it does not stop the run. The adaptive mode needs
        no check: it lowers the step itself.
    allow_overlap : bool
        Start even if bodies overlap each other or walls deeper than
        ``overlap_tolerance`` (otherwise ValueError naming the pairs and depths).
    overlap_tolerance : float or None
        Initial overlap tolerated silently, m; None → a hundredth of the smallest voxel.

    Attributes
    ----------
    scene : Scene
    model : ContactModel
    ids : (B,) int
        Body ids of the rows of the live state arrays ``pos``, ``quat``, ``vel``,
        ``angvel``, ``angmom`` (the engine's own arrays; the scene's bodies are updated
        by :meth:`sync`, before every callback and at the end of :meth:`run`).
    wall_ids : (W,) int
    wall_pos, wall_vel : (W, 3) float
    wall_force : (W, 3) float
        Force each wall received at the last step, N.
    wall_work : (W,) float
        Work each wall has done on the grains since the engine was made, J
        (``Σ -f_wall · v_wall dt`` over the steps; rows follow ``wall_ids``).
    initial_overlaps : list of Overlap
        What the start-up check found (above the tolerance).

    Walls are driven with :meth:`set_wall_velocity` (a constant velocity) or
    :meth:`set_wall_target` (a servo towards a target force); either may be called
    between steps, during a run.
    timestep : TimeStep
        The time-step rule; ``timestep.dt`` is the step in force (also :attr:`dt`).
    dt_critical : float
        Critical-step bound of the current bodies (every node in contact), s.
    """

    def __init__(self, scene, *, params=None, allow_large_dt=False, allow_overlap=False, overlap_tolerance=None):
        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be a Scene, got {type(scene).__name__}")
        self.scene = scene
        self.params = ContactParams.from_material(scene.material) if params is None else params
        if not isinstance(self.params, ContactParams):
            raise TypeError(f"params must be a ContactParams, got {type(self.params).__name__}")
        self.model = ContactModel(self.params)
        self.allow_large_dt = bool(allow_large_dt)
        self.timestep = TimeStep(scene.dt, mode=scene.dt_mode, safety=scene.dt_safety)
        self._version = None
        self._result = None
        self._fast_result_valid = False
        self.crossing = None  # (ratio, body id) when the last step() stopped at a watched criterion
        #: work of the steps so far (:data:`WORK_TERMS`, J), summed by the integrator kernel
        self.work = np.zeros(len(WORK_TERMS))
        #: energy dissipated by Coulomb slip so far, J (the contact kernel's slip work, summed every step)
        self.friction = 0.0
        self._servos = {}  # wall id -> WallServo
        self._work = {}  # wall id -> J, kept across repacks
        self._pack()
        if not scene.bodies:
            log.warning("scene has no bodies")
        tol = overlap_tolerance
        if tol is None:
            voxels = [b.particle.voxel_size for b in scene.bodies.values()]
            tol = 0.01 * min(voxels) if voxels else 0.0
        self.initial_overlaps = self.model.overlaps(self.ids, self.pos, self.quat, self.wall_pos, tolerance=tol)
        if self.initial_overlaps:
            lines = [
                f"body {o.a} and {'wall' if o.b_is_wall else 'body'} {o.b}: "
                f"{o.depth:.3g} m deep ({o.n_nodes} nodes)"
                for o in self.initial_overlaps[:10]
            ]
            more = len(self.initial_overlaps) - len(lines)
            text = "; ".join(lines) + (f"; and {more} more" if more > 0 else "")
            if not allow_overlap:
                raise ValueError(
                    f"initial overlaps deeper than {tol:.3g} m: {text}. Move the bodies apart or pass "
                    "allow_overlap=True (the overlap is then released as a repulsion at the first step)"
                )
            log.warning("initial overlaps: %s", text)

    # ------------------------------------------------------------------ packing
    def _pack(self):
        """Read the scene into the packed arrays; sync the contact model's bodies and walls."""
        scene = self.scene
        model = self.model
        if hasattr(self, "wall_work"):  # the live work account survives a repack
            self._work.update(zip(self.wall_ids.tolist(), self.wall_work.tolist()))
        ts = self.timestep
        if ts.dt_max != scene.dt or ts.mode != scene.dt_mode or ts.safety != scene.dt_safety:
            # the scene's time step was changed from outside (sync_from_scene): a new rule
            self.timestep = TimeStep(scene.dt, mode=scene.dt_mode, safety=scene.dt_safety)
            self._dt_last = None  # (the next step's spring increment is the new rule's step, as before)
            if self._version == scene.version:
                self._check_dt(initial=False)
        if self._version != scene.version:
            gone = [i for i in model.ids.tolist()
                    if i not in scene.bodies or model.particle(i) is not scene.bodies[i].particle]
            have = set(model.ids.tolist()) - set(gone)
            new = [i for i in scene.bodies if i not in have]
            for i in gone:
                # a broken grain's fragments (meta parent) take over its tangential histories
                frags = [(j, scene.bodies[j].particle) for j in new if scene.bodies[j].meta.get("parent") == i]
                if frags:
                    model.replace_body(i, frags)
                    have.update(j for j, _ in frags)
                else:
                    model.remove_body(i)
            for i in new:
                if i not in have:
                    model.add_body(i, scene.bodies[i].particle)
            wall_have = set(model.wall_ids.tolist())
            for i in list(wall_have):
                if i not in scene.walls:
                    model.remove_wall(i)
            for i, w in scene.walls.items():
                if i not in wall_have:
                    model.add_wall(i, w.normal)
                elif not np.array_equal(model._walls[i], w.normal):
                    model.remove_wall(i)
                    model.add_wall(i, w.normal)
            self._check_dt(initial=self._version is None)
            self._version = scene.version
        self.ids = model.ids
        self.wall_ids = model.wall_ids
        bodies = [scene.bodies[i] for i in self.ids.tolist()]
        nb = len(bodies)
        # Strategy: gather every body's state into arrays at once, then check them at once
        # (a breakage repacks this: it must not cost a loop of numpy calls per body)
        def rows(name, width):
            return np.array([getattr(b, name) for b in bodies], dtype=np.float64).reshape(nb, width)

        mass = np.array([b.particle.mass for b in bodies], dtype=np.float64).reshape(nb)
        inertia = np.array([b.particle.inertia for b in bodies], dtype=np.float64).reshape(nb, 3)
        bad = ~(np.isfinite(mass) & (mass > 0.0))
        if np.any(bad):
            k = int(np.argmax(bad))
            raise ValueError(f"body {bodies[k].id}: mass must be finite and > 0, got {mass[k]!r}")
        bad = ~np.all(np.isfinite(inertia) & (inertia > 0.0), axis=1)
        if np.any(bad):
            k = int(np.argmax(bad))
            raise ValueError(f"body {bodies[k].id}: principal inertia must be finite and > 0, got {inertia[k].tolist()}")
        state = {name: rows(name, w) for name, w in (("pos", 3), ("quat", 4), ("vel", 3), ("angvel", 3), ("force", 3),
                                                    ("torque", 3))}
        for name, v in state.items():
            bad = ~np.all(np.isfinite(v), axis=1)
            if np.any(bad):
                k = int(np.argmax(bad))
                raise ValueError(f"body {bodies[k].id}: {name} must be finite, got {v[k].tolist()}")
        self.pos = state["pos"]
        self.quat = _unit_rows(state["quat"])
        self.vel = state["vel"]
        self.angvel = state["angvel"]
        self.angmom = np.array([b.angmom if b.angmom is not None else b.angular_momentum() for b in bodies],
                               dtype=np.float64).reshape(nb, 3)
        self.inv_mass = 1.0 / mass
        self.inertia = inertia
        self.fixed = np.array([b.fixed for b in bodies], dtype=np.bool_).reshape(nb)
        self.ext_force = state["force"]
        self.ext_torque = state["torque"]
        self._has_ext = bool(np.any(self.ext_force) or np.any(self.ext_torque))
        walls = [scene.walls[i] for i in self.wall_ids.tolist()]
        self.wall_pos = np.array([w.point for w in walls], dtype=np.float64).reshape(len(walls), 3)
        self.wall_vel = np.array([w.velocity for w in walls], dtype=np.float64).reshape(len(walls), 3)
        self.wall_force = np.zeros((len(walls), 3))
        self.wall_work = np.array([self._work.get(int(i), 0.0) for i in self.wall_ids], dtype=np.float64)
        self._servos = {i: s for i, s in self._servos.items() if i in scene.walls}
        self._servo_rows = [(int(np.flatnonzero(self.wall_ids == i)[0]), s, scene.walls[i].normal.copy())
                            for i, s in self._servos.items()]
        self._force = np.zeros((nb, 3))
        self._torque = np.zeros((nb, 3))
        self._gravity = np.asarray(scene.gravity, dtype=np.float64).copy()
        self._fast_result_valid = False

    def _check_dt(self, initial):
        """Refuse (at start, fixed dt) or warn (after bodies changed mid-run) when dt > the stable step."""
        dt_c = self.model.critical_timestep()
        self.dt_critical = dt_c
        what = f"the {len(self.model.ids)} bodies (kn = {self.params.kn:.3g} N/m, ks = {self.params.ks:.3g} N/m, " \
               f"{self.params.stiffness})"
        if initial:
            self.timestep.check_start(dt_c, what=what, allow=self.allow_large_dt)
        elif not self.timestep.adaptive and self.timestep.dt_max > self.timestep.stable(dt_c):
            # mid-run (new fragments are smaller): a long run is not stopped, only warned
            # about, once per halving of the estimate so a cascade of breakages stays readable
            warned = getattr(self, "_dt_warned", math.inf)
            msg = (f"fixed time step dt = {self.timestep.dt_max:.4g} s is above the stable time step "
                   f"{self.timestep.stable(dt_c):.4g} s of {what}; running anyway")
            if dt_c < 0.5 * warned:
                self._dt_warned = dt_c
                log.warning(msg)
            else:
                log.debug(msg)

    # ------------------------------------------------------------------ checkpoints
    #: Attributes that :meth:`set_state` does not restore: the scene and model objects,
    #: the configuration and what :meth:`_pack` derives from the scene's bodies (masses,
    #: inertia, external loads, buffers). Everything else is state and is saved.
    _NOT_STATE = frozenset({
        "scene", "params", "model", "_version", "_result", "_fast_result_valid", "ids",
        "wall_ids", "inv_mass", "inertia", "fixed", "ext_force", "ext_torque", "_has_ext", "_force", "_torque",
        "_gravity", "initial_overlaps", "crossing",
    })

    def get_state(self):
        """The engine's state between two steps (copies): its live arrays, its other state, and the model's.

        Generic over the engine's attributes (all but :attr:`_NOT_STATE`): positions,
        orientations, velocities, angular velocities and momenta of the bodies in row
        order, the walls' positions, velocities and last forces, the time-step state;
        ``model`` is :meth:`ContactModel.get_state`. Bodies changed in the scene since
        the last step are packed first (what the next step would do), so the state
        matches the scene.
        """
        import copy

        if self.scene.version != self._version:
            self.sync_from_scene()
        out = {k: copy.deepcopy(v) for k, v in vars(self).items() if k not in self._NOT_STATE}
        out["ids"] = np.array(self.ids)
        out["model"] = self.model.get_state()
        return out

    def set_state(self, state):
        """Restore :meth:`get_state`'s state into an engine built on the same scene (same bodies in the same order)."""
        import copy

        state = dict(state)
        ids = np.asarray(state.pop("ids"))
        model = state.pop("model")
        if self.scene.version != self._version:
            self.sync_from_scene()
        if not np.array_equal(ids, self.ids):
            raise ValueError(f"the engine state is for bodies {ids.tolist()}; this engine holds {self.ids.tolist()}")
        for k, v in state.items():
            cur = getattr(self, k, None)
            if isinstance(cur, np.ndarray) and (not isinstance(v, np.ndarray) or v.shape != cur.shape):
                raise ValueError(f"engine state {k!r} has shape {np.shape(v)}, the engine's is {cur.shape}")
        for k in [k for k in vars(self) if k not in self._NOT_STATE and k not in state]:
            delattr(self, k)
        for k, v in state.items():
            setattr(self, k, copy.deepcopy(v))
        self.model.set_state(model)

    def critical_timestep(self):
        """Critical-step bound of the current bodies (every node in contact), s."""
        return self.model.critical_timestep()

    @property
    def dt(self):
        """The step in force, s (the last one integrated with; ``scene.dt`` before the first)."""
        return self.timestep.dt

    def dt_range(self):
        """``(smallest, largest)`` step since the last call, s (the time series records them)."""
        return self.timestep.take_range()

    def sync(self):
        """Write the engine's packed state back into ``scene.bodies``, ``scene.walls``, time and step.

        Bodies removed from the scene since the last step (a breakage replaced them) are
        skipped; bodies added since keep the state they were given.
        """
        scene = self.scene
        for s, i in enumerate(self.ids.tolist()):
            b = scene.bodies.get(i)
            if b is None:
                continue
            b.pos = self.pos[s].copy()
            b.quat = self.quat[s].copy()
            b.vel = self.vel[s].copy()
            b._angvel = self.angvel[s].copy()
            b.angmom = self.angmom[s].copy()
        for s, i in enumerate(self.wall_ids.tolist()):
            w = scene.walls.get(i)
            if w is None:
                continue
            w.point = self.wall_pos[s].copy()
            w.velocity = self.wall_vel[s].copy()
            self._work[i] = float(self.wall_work[s])

    # ------------------------------------------------------------------ walls
    def _wall_row(self, id):
        hit = np.flatnonzero(self.wall_ids == int(id))
        if hit.size == 0:
            raise KeyError(f"no wall with id {id} (walls: {self.wall_ids.tolist()})")
        return int(hit[0])

    def set_wall_velocity(self, id, velocity):
        """Move wall ``id`` at a constant ``velocity`` (3-vector, m/s) from the next step on.

        Ends a servo control of that wall (:meth:`set_wall_target`).
        """
        if self.scene.version != self._version:
            self._pack()
        r = self._wall_row(id)
        v = np.array(velocity, dtype=np.float64).reshape(-1)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"wall velocity must be a finite 3-vector in m/s, got {velocity!r}")
        self._servos.pop(int(id), None)
        self._servo_rows = [t for t in self._servo_rows if t[0] != r]
        self.wall_vel[r] = v
        self.scene.walls[int(id)].velocity = v.copy()

    def set_wall_target(self, id, force, *, max_speed, gain=0.1):
        """Drive wall ``id`` by a servo towards a compressive ``force`` (N) from the next step on.

        Each step the wall moves along its normal at
        :func:`~idem_yade.mechanics.servo.servo_speed` of the force it received in that
        step and of its contact stiffness (node stiffness × penetrating nodes): at most
        ``max_speed`` (m/s), closing the fraction ``gain`` of the force error per step. A
        stress σ on a wall of area A is the force σ A. Returns the
        :class:`~idem_yade.mechanics.servo.WallServo`.
        """
        if self.scene.version != self._version:
            self._pack()
        r = self._wall_row(id)
        servo = force if isinstance(force, WallServo) else WallServo(float(force), float(max_speed), float(gain))
        self._servos[int(id)] = servo
        self._servo_rows = [t for t in self._servo_rows if t[0] != r]
        self._servo_rows.append((r, servo, self.scene.walls[int(id)].normal.copy()))
        return servo

    def wall_target(self, id):
        """The :class:`~idem_yade.mechanics.servo.WallServo` driving wall ``id``, or None."""
        return self._servos.get(int(id))

    # ------------------------------------------------------------------ stepping
    @property
    def last_contacts(self):
        """:class:`ContactResult` of the last step (details only if it was asked for)."""
        if self._result is None and self._fast_result_valid:
            self._result = self.model.last_result()
        return self._result

    def _advance(self, n, want_details_last, until=None):
        """``n`` steps, or fewer: up to the one that lands on the time ``until`` (s), shortened to end there
        (:func:`~idem_yade.mechanics.timestep.land_on`). Returns the steps done."""
        scene = self.scene
        model = self.model
        ts = self.timestep
        step_dt = ts.next
        # the step that brought the bodies here (a last step shortened onto a target is not ts.dt):
        # the tangential springs' increment
        dt = getattr(self, "_dt_last", None) or ts.dt
        damping = scene.damping
        gravity = self._gravity
        pos, quat, vel, angvel, angmom = self.pos, self.quat, self.vel, self.angvel, self.angmom
        wall_pos, wall_vel = self.wall_pos, self.wall_vel
        has_walls = wall_pos.shape[0] > 0
        work = self.wall_work
        servo_rows = self._servo_rows
        watching = model._watch_code != 0
        fpar_out = model._fpar
        self.crossing = None
        done = 0
        for k in range(n):
            # a step that may land on ``until`` keeps its details: it is chosen after its contacts
            details = want_details_last and (k == n - 1 or (until is not None and may_land(scene.time, until, ts.dt)))
            if details:
                self._result = model.compute(self.ids, pos, quat, vel, angvel, wall_pos, wall_vel, dt,
                                             want_details=True)
                force, torque, wall_force = self._result.force, self._result.torque, self._result.wall_force
            else:
                # Strategy: the per-step path builds no ContactResult (a few µs);
                # last_contacts builds one from the model's buffers when asked.
                force, torque, wall_force = model.compute_forces(pos, quat, vel, angvel, wall_pos, wall_vel, dt)
                self._result = None
                self._fast_result_valid = True
            crossed = watching and fpar_out.item(F_RATIO) >= RATIO_STOP
            if crossed:
                if self._result is None:  # this step's node records, before the next step overwrites them
                    self._result = model.last_result(details=True)
                self.crossing = model.watched()
            if self._has_ext:
                force = force + self.ext_force
                torque = torque + self.ext_torque
            dt = step_dt(model._fpar.item(F_DT_CRIT))
            landed = False
            if until is not None:
                dt, landed = land_on(scene.time, dt, until)
                if landed and want_details_last and not details and k != n - 1:
                    dt = 0.5 * (until - scene.time)  # (the step grew by half at once) land on the next one
                    landed = False
            self.friction += model._fpar.item(F_DISSIPATION)
            _integrate_kernel(pos, quat, vel, angvel, angmom, self.inv_mass, self.inertia, self.fixed,
                              force, torque, gravity, damping, dt, wall_force, wall_vel, self.work)
            if has_walls:
                wf = model._wall_force
                if servo_rows:
                    fpar = model._fpar  # each wall's contact stiffness in fpar[N_FPAR:]
                    for r, servo, nrm in servo_rows:
                        v = servo_speed(-float(wf[r] @ nrm), servo.force, float(fpar[N_FPAR + r]), dt,
                                        servo.max_speed, servo.gain)
                        wall_vel[r] = v * nrm
                # work of the walls on the grains: force at x_n times the move to x_n+1
                work -= dt * np.einsum("ij,ij->i", wf, wall_vel)
                wall_pos += wall_vel * dt
            scene.step += 1
            scene.time += dt
            done += 1
            if crossed or landed:
                break
        self._dt_last = dt
        if has_walls:
            self.wall_force = model._wall_force.copy()
        return done

    def step(self, n=1, *, want_details=False, until=None, strengths=None, criterion="both"):
        """Advance ``n`` steps; the last one keeps contact details if ``want_details``. Returns the steps done.

        ``until`` (s): stop earlier, at the step that reaches this time, shortened to land
        on it (:func:`~idem_yade.mechanics.timestep.land_on`; none if the time is reached
        already).

        ``strengths`` (``{body id: σ_B, Pa}``, optional): watch the breakage criterion
        (``criterion``, :meth:`ContactModel.watch <idem_yade.mechanics.contact.ContactModel.watch>`)
        at every step, and stop after the first step at which a watched body's ratio
        reaches :data:`RATIO_STOP`: that step keeps its contact details
        (:attr:`last_contacts`) and :attr:`crossing` is ``(ratio, body id)`` (None when
        the run went the ``n`` steps). None: no watch (the model's watch is cleared).
        """
        n = int(n)
        if n < 0:
            raise ValueError(f"number of steps must be >= 0, got {n}")
        self.crossing = None
        if until is not None:
            until = float(until)
            if not math.isfinite(until):
                raise ValueError(f"until must be a finite time in s, got {until!r}")
            if reached(self.scene.time, until):
                return 0
        if self.scene.version != self._version:
            self.sync_from_scene()
        self.model.watch(strengths, criterion)
        return self._advance(n, want_details, until)

    def sync_from_scene(self):
        """Re-read the scene (after bodies or walls were changed from outside the engine).

        The contact model takes the changes at once: the new bodies' geometry (node
        areas, clusters) and, after bodies were replaced or removed, the pair list updated
        around them (:meth:`ContactModel.update_pairs
        <idem_yade.mechanics.contact.ContactModel.update_pairs>`), so that a host calling
        this at a breakage makes the step after it cost about a normal step.
        """
        self._pack()
        self.model.update_pairs(self.pos, self.quat, self.wall_pos)

    def run(self, n_steps, *, callback=None, every=None, progress=True, progress_every=5.0):
        """Advance ``n_steps`` steps, calling ``callback(engine)`` every ``every`` steps.

        The step just before each callback keeps contact details
        (``engine.last_contacts.node_forces(id)`` / ``.patches(id)``). The callback runs
        between steps with the scene up to date (``scene.bodies[id].pos`` ...); it may
        change body states, add, remove or replace bodies (``scene.replace_body``) and
        walls — the engine re-reads the scene after every callback. Return ``False``
        from the callback to stop the run.

        Progress (step, time, steps/s) goes to the logger every ``progress_every``
        seconds of wall time and, with ``progress=True``, to stderr as well.

        Returns
        -------
        int
            Number of steps done.
        """
        n_steps = int(n_steps)
        if n_steps < 0:
            raise ValueError(f"n_steps must be >= 0, got {n_steps}")
        if callback is not None:
            every = int(every) if every is not None else 1
            if every < 1:
                raise ValueError(f"every must be >= 1, got {every}")
        if self.scene.version != self._version:
            self._pack()
        self.model.watch(None)  # every step runs: no criterion watch stops it
        t_start = _time.perf_counter()
        t_last = t_start
        step_last = 0
        done = 0
        # chunks short enough to check the clock for the progress display
        chunk_max = 1000
        while done < n_steps:
            chunk = min(n_steps - done, chunk_max)
            if callback is not None:
                chunk = min(chunk, every - self.scene.step % every)
            hook_now = callback is not None and (self.scene.step + chunk) % every == 0
            self._advance(chunk, hook_now)
            done += chunk
            stop = False
            if hook_now:
                self.sync()
                stop = callback(self) is False
                self._pack()
            now = _time.perf_counter()
            if now - t_last >= progress_every or done == n_steps or stop:
                rate = (done - step_last) / max(now - t_last, 1e-12)
                line = (f"step {self.scene.step} ({done}/{n_steps}), t = {self.scene.time:.6g} s, "
                        f"{rate:.0f} steps/s, {len(self.ids)} bodies")
                log.info(line)
                if progress:
                    sys.stderr.write(line + "\n")
                    sys.stderr.flush()
                t_last = now
                step_last = done
            if stop:
                log.info("run stopped by the callback at step %d", self.scene.step)
                break
        self.sync()
        return done
