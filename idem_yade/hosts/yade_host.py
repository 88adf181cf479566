"""YADE hosts the simulation: image-based grains as YADE bodies, driven by our node contacts.

Contract: this is the only module of ``idem_yade`` that imports ``yade``; it can only be
imported inside the ``yade`` executable (YADE 2023.02a, Debian). YADE owns the bodies,
the time integration (``NewtonIntegrator``, with its local damping), the walls' motion,
the GUI and its tools; :mod:`idem_yade.mechanics.contact` computes every contact. With
``YadeHost(motion="engine")`` the host moves the grains and walls itself instead (the
standalone engine's integrator, :mod:`idem_yade.mechanics.integrator`) and writes their
states into ``O.bodies``: the standalone engine's trajectory and speed in YADE's loop
(:class:`YadeHost`, docs/yade.md). Units are SI;
YADE's conventions are converted here only:

- a grain is an **aspherical** body whose state is the world placement of its
  :class:`~idem_yade.particles.particle.ImageParticle` (``state.pos`` = centroid,
  ``state.ori`` = body → world, ``state.inertia`` = principal moments, and
  ``state.angMom`` set with ``state.angVel``, which YADE needs, DESIGN.md §9);
- its shape is a :class:`yade.wrapper.LevelSet` made from ``-D`` (YADE's fields are
  negative inside) resampled on a grid centred on the centroid and aligned with the
  principal axes, with our surface nodes: it is for the 3D view only;
- every grain and wall has ``mask = 0``, so a YADE collider, if one runs, makes no
  interaction of its own;
- our forces are written as YADE *permanent* forces (``O.forces.setPermF/setPermT``),
  set anew at every step (a force equal to the one written before, as the zero
  force of a grain out of contact, is not rewritten: the host owns its bodies'
  permanent forces, and a script that clears them, ``O.forces.reset()``, must not run
  between its steps), so the same step function works from a ``PyRunner`` in
  ``O.engines`` (``O.run()``, the GUI) and from the faster Python loop
  :meth:`YadeHost.run`; ``O.forces.f(id)`` reads them as usual;
- the states are read in one call for all grains (:func:`_bulk_state_call`), so a
  grain of the host must be erased through it (:meth:`YadeHost.remove`,
  :meth:`YadeHost.replace`), never with ``O.bodies.erase`` behind its back (YADE aborts
  on an erased id).

:class:`YadeSimHost` is the YADE side of :class:`idem_yade.simulation.Simulation`
(breakage, outputs); :func:`idem_yade.yade_run.run_script` is what the scripts in
``yade_scripts/`` run.

Step order (both ways): our contact step reads the states left by the previous
``NewtonIntegrator`` pass, writes forces, then ``NewtonIntegrator`` integrates; the
standalone engine (:mod:`idem_yade.mechanics.integrator`) is built to the same order.

Time step (:mod:`idem_yade.mechanics.timestep`, the standalone engine's rule): after
each contact step the host sets ``O.dt`` to the step the ``NewtonIntegrator`` pass that
follows integrates with — ``min(dt, safety × dt_c)`` in the adaptive mode, ``dt_c`` the
critical step of the bodies in contact; a fixed ``dt`` above the stable one is refused by
:meth:`YadeHost.install`, before the first step.
"""

from __future__ import annotations

import __main__
import collections
import gc
import itertools
import logging
import math
import os
import queue
import struct
import threading
import time
from dataclasses import dataclass

import numba
import numpy as np

import yade
from yade import wrapper as _yw
from yade import Quaternion as _Quaternion, Vector3 as _Vector3, Vector3i as _Vector3i

from ..particles import field as _field
from ..mechanics._contact_kernel import F_DISSIPATION, F_DT_CRIT, F_ELASTIC, F_MAX_OVERLAP, N_FPAR
from ..mechanics.contact import ContactModel, ContactParams, ContactResult
from ..mechanics.integrator import WORK_TERMS, _integrate_kernel, step_work
from ..mechanics.timestep import DEFAULT_SAFETY, TimeStep
from ..particles.frames import check_quat, quat_to_matrix
from ..particles.particle import ImageParticle
from ..mechanics.scene import _vec3
from ..mechanics.servo import WallServo, servo_speed
from ..results.analysis import kinetic_energy as _kinetic_energy
from ..results.palette import grain_colour
from .base import BodyView, HostBase, initial_of, overlap_tolerance, refuse_overlaps

__all__ = [
    "YadeHost",
    "YadeSimHost",
    "HostTimings",
    "level_set_shape",
    "levelset_mass_properties",
    "YADE_NONDIAGONAL_LIMIT",
    "particle_body",
    "wall_body",
]

log = logging.getLogger(__name__)

_chain = itertools.chain.from_iterable

#: The contact step without a ContactResult uses ContactModel's kernel entry and its
#: force buffers, as :mod:`idem_yade.mechanics.integrator` does; the public
#: :meth:`ContactModel.compute` is used when any of these is missing (checked once the
#: model has packed its bodies).
_FAST_ATTRS = ("_run_kernel", "_dirty", "_force", "_torque", "_wall_force", "_info", "_pairs", "_fpar", "_F64_0x3")

O = yade.O
_ZERO = (0.0, 0.0, 0.0)
_LABELS = itertools.count()
_consume = collections.deque(maxlen=0).extend  # runs an iterator of calls (map) without keeping results
_compress = itertools.compress


def _bulk_state_call(name):
    """YADE's one-call reader or writer of many bodies' states, ``Subdomain.<name>``, or None where this YADE has none.

    ``Subdomain.getStateValuesFromIds(ids)`` (made for YADE's MPI parallelism; built into
    Debian's 2023.02a, it needs no MPI run and no subdomain in the scene) returns one flat
    list of floats, 13 per body of ``ids``: ``pos`` (3), ``vel`` (3), ``angVel`` (3), ``ori``
    as (x, y, z, w): the C++ doubles, exactly; ``setStateValuesFromIds(ids, values)``
    writes such a list (``angMom`` is in neither). An erased id aborts the process (a
    failed assertion in YADE), so only the host's own ids are ever passed.
    """
    sub = getattr(_yw, "Subdomain", None)
    if sub is None:
        return None
    try:
        return getattr(sub(), name)
    except Exception:  # pragma: no cover (a YADE build without it)
        return None


#: ``ids -> [13 floats per body]``, one C++ call (:func:`_bulk_state_call`); None → per-body reads
_READ_STATES = _bulk_state_call("getStateValuesFromIds")
#: ``(ids, [13 floats per body])``, one C++ call; None → per-body writes
_WRITE_STATES = _bulk_state_call("setStateValuesFromIds")

#: :class:`YadeHost`'s ways of moving the grains
MOTIONS = ("newton", "engine")


def _check_particle(particle):
    if not isinstance(particle, ImageParticle):
        raise TypeError(f"particle must be an ImageParticle, got {type(particle).__name__}")
    return particle


# =======================================================================================
# shapes and bodies
# =======================================================================================


#: YADE's limit on the non-diagonality of a LevelSet's own inertia (``LevelSet::init``,
#: which prints "<ERROR> ... local frame is non-inertial" above it) and the share of it
#: that :func:`level_set_shape` allows itself before it refines the grid.
YADE_NONDIAGONAL_LIMIT = 5.0e-3
_NONDIAGONAL_TARGET = 0.6 * YADE_NONDIAGONAL_LIMIT


def levelset_mass_properties(phi, spacing, *, smear=None):
    """Volume, centre and inertia that YADE 2023.02a's ``LevelSet::init`` computes from a grid.

    A plain-numpy replica of YADE's quadrature, so that a shape can be checked before
    YADE sees it: every grid cell is weighted by a smeared Heaviside of ``phi`` at its
    lowest corner (``phiRef = sqrt(3/4) spacing / smearCoeff``) and placed at its
    centre; the inertia is about the volume's centre, in the grid's axes.

    Parameters
    ----------
    phi : (nx, ny, nz) float array
        YADE's distance field (negative inside), x-first, on a grid whose point (0, 0, 0)
        sits at ``-spacing * (n - 1) / 2`` (centred, as :func:`level_set_shape` builds it).
    spacing : float
        Grid spacing, m.
    smear : float or None
        ``LevelSet.smearCoeff``; None → YADE's default (read from a fresh LevelSet).

    Returns
    -------
    volume : float
        m³.
    centre : (3,) float64
        m, in the grid's axes about the grid's centre.
    inertia : (3, 3) float64
        Volume-weighted (m⁵), about ``centre``.
    nondiagonality : float
        ``|I - diag(I)| / |diag(I)|`` (Frobenius norms): what YADE compares with
        :data:`YADE_NONDIAGONAL_LIMIT`.
    """
    phi = np.asarray(phi, dtype=np.float64)
    h = float(spacing)
    if smear is None:
        smear = float(_yw.LevelSet().smearCoeff)
    cells = phi[:-1, :-1, :-1]
    ref = math.sqrt(0.75) * h / smear if smear != 0.0 else 0.0
    x = -cells / ref if ref > 0.0 else np.zeros_like(cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        smeared = 0.5 * (1.0 + x + np.sin(math.pi * x) / math.pi)
    dv = np.where(np.abs(cells) < ref, smeared, np.where(cells <= 0.0, 1.0, 0.0)) * h ** 3
    idx = np.nonzero(dv > 0.0)
    w = dv[idx]
    half = (np.array(phi.shape) - 1) / 2.0
    pts = h * (np.stack(idx, axis=1) - half + 0.5)
    vol = float(w.sum())
    centre = (pts * w[:, None]).sum(axis=0) / vol
    r = pts - centre
    second = np.einsum("n,ni,nj->ij", w, r, r)
    inertia = np.trace(second) * np.eye(3) - second
    diag = np.diag(np.diag(inertia))
    return vol, centre, inertia, float(np.linalg.norm(inertia - diag) / np.linalg.norm(diag))


def level_set_shape(particle, *, spacing=None, margin=2.0, color=None):
    """A YADE ``LevelSet`` shape of ``particle`` in its principal (body) frame, for display.

    The field handed to YADE is minus the signed distance of the particle's **voxels**
    (:func:`idem_yade.particles.field.signed_distance` of its mask, not smoothed),
    resampled by trilinear interpolation on a regular grid of the body frame (origin at
    the centroid, axes along the principal axes of the voxels; x-first nested lists, as
    YADE wants). The shape's surface nodes are the particle's own nodes (body frame).

    Why the voxels and not the smoothed field ``D`` the contacts use: YADE computes the
    shape's volume, centre and inertia from the grid (:func:`levelset_mass_properties`
    replicates it) and reports a frame that is not principal for them ("<ERROR>
    LevelSet ... local frame is non-inertial" above a non-diagonality of 0.005). The
    body's principal frame is that of its voxels, and the smoothing rounds a fragment's
    sharp fracture edges away unevenly (5-45 % of the volume of a fragment of a 12-24
    voxel grain), so the smoothed shape's axes are not the voxels' (non-diagonality up
    to 0.04 over 60 such fragments; 0.006-0.008 for the fragments of the fracture demo
    at 24 voxels, which YADE reported). The voxels' own signed distance keeps the volume
    within 1-4 % and the axes within 0.0066 at the voxel spacing h. Where that is above
    0.003 the voxels are split into k³ sub-voxels (k = 2, 3, 4; zero level on the voxel
    faces, corners cut over h/k only) on a grid of spacing h/k: k = 2 brought all 70
    grains and fragments tried to 0.003 or less (volume within 2 %). The contact surface
    (smoothed) and this one differ by less than a voxel.

    Parameters
    ----------
    particle : ImageParticle
    spacing : float or None, keyword-only
        Grid spacing, m; None → the particle's voxel size, refined as said above (and
        for a grain only a few voxels thick). A given spacing is used as it is, on the
        voxels' signed distance without sub-voxels.
    margin : float
        Grid points beyond the grain's extent along each body axis, in units of
        ``spacing`` (>= 1, so the surface is closed).
    color : (3,) float or None
        RGB in [0, 1] for the 3D view.

    Returns
    -------
    yade.wrapper.LevelSet

    Notes
    -----
    YADE's ``LevelSet.volume()``/``center()`` are not used: mass, centroid and inertia
    come from the particle's voxels (its centre comes out half a spacing off the origin,
    by its quadrature); the shape asks for its volume once at creation, so that YADE
    checks it then. Cost here (a loaded 2-core machine): about 10 ms for a 20-voxel
    grain (33×27×27 grid), 0.1-0.2 s for a 48-voxel one and 0.4 s for a 75-voxel one
    (105×85×77): the voxels' distance transform, the resampling and YADE's copy of the
    grid; about 1.5 times the cost of resampling the smoothed field.
    """
    particle = _check_particle(particle)
    h = particle.voxel_size if spacing is None else float(spacing)
    if not (math.isfinite(h) and h > 0.0):
        raise ValueError(f"spacing must be a finite positive length in m, got {spacing!r}")
    margin = float(margin)
    if not (math.isfinite(margin) and margin >= 1.0):
        raise ValueError(f"margin must be >= 1 grid spacing, got {margin!r}")
    # Strategy: a grid symmetric about the centroid (index n_a is the origin), so the
    # shape's frame is exactly the body frame YADE integrates. A grain so thin that its
    # inside spans fewer than 3 grid planes along an axis (a chip) is resampled finer:
    # YADE sizes its bounding box from the inside grid points. The field is the signed
    # distance of the voxels, each split into k³ sub-voxels (zero level on the voxel
    # faces, corners cut over h/k only), on a grid of spacing h/k: k grows until YADE's
    # own inertia check passes with a margin.
    extent = np.abs(particle.voxel_centres("body")).max(axis=0) + 0.5 * math.sqrt(3.0) * particle.voxel_size
    for k in (1, 2, 3, 4):
        step = h / k
        field, origin, field_h = _voxel_distance(particle, k)
        phi, n = _resample_minus_d(particle, field, origin, field_h, step, extent, margin)
        if spacing is not None:
            break
        inside = np.nonzero(phi <= 0.0)
        if any(np.unique(ix).size < 3 for ix in inside) and k < 4:
            continue
        ratio = levelset_mass_properties(phi, step)[3]
        if ratio <= _NONDIAGONAL_TARGET:
            break
        if k == 4 and ratio > YADE_NONDIAGONAL_LIMIT:
            log.warning("LevelSet of a %d-voxel grain: non-diagonal inertia %.4f at spacing h/4 "
                        "(YADE's limit %.3g); YADE will report it", particle.n_voxels, ratio,
                        YADE_NONDIAGONAL_LIMIT)
    ls_grid = _yw.RegularGrid(
        min=_Vector3(*(-step * n).tolist()), nGP=_Vector3i(*(int(k) for k in 2 * n + 1)), spacing=step
    )
    nodes = particle.nodes.tolist()
    shape = _yw.LevelSet(lsGrid=ls_grid, distField=phi.tolist(), surfNodes=nodes, nSurfNodes=len(nodes))
    if color is not None:
        shape.color = _Vector3(*_vec3("color", color).tolist())
    # YADE checks a LevelSet lazily, when something first asks for its volume or centre
    # (the 3D view drawing it, for one); ask now, so that any report comes at creation
    shape.volume()
    return shape


def _voxel_distance(particle, k=1):
    """Signed distance (m, > 0 inside) of the particle's voxels, each split into ``k``³ sub-voxels, unsmoothed.

    Returns ``(field, origin, spacing)``: the field on a grid of spacing ``h / k`` whose
    index (0, 0, 0) sits at grid-frame ``origin`` (m), the centre of the first
    sub-voxel of the particle's padded field grid.
    """
    pad, h = particle.pad, particle.voxel_size
    core = np.ascontiguousarray(particle.mask[pad:-pad, pad:-pad, pad:-pad])
    if k > 1:
        core = np.repeat(np.repeat(np.repeat(core, k, axis=0), k, axis=1), k, axis=2)
    raw = _field.signed_distance(core, h / k, pad=pad * k)
    origin = particle.field_origin + h * (-0.5 + 0.5 / k)
    return np.ascontiguousarray(raw), origin, h / k


def _resample_minus_d(particle, field, origin, field_h, h, extent, margin):
    """``-field`` (> 0 inside, on a grid of spacing ``field_h`` from grid-frame ``origin``) on the body-frame grid of spacing ``h``.

    Returns the x-first array and its half-sizes ``n``. Grid points beyond the field's
    box (at least its padding outside the grain) get the value at the nearest point of
    the box minus the distance to it (continuous at the box, still outside).
    """
    n = np.ceil(extent / h + margin).astype(np.int64)
    axes = [h * np.arange(-k, k + 1) for k in n]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    pg = particle.body_to_grid(grid)
    d, _ = _field.trilinear(field, origin, field_h, pg)
    beyond = d < -1e29  # field.OUTSIDE: outside the field's box
    if np.any(beyond):
        eps = 1e-6 * field_h
        lo = origin + eps
        hi = origin + field_h * (np.array(field.shape) - 1) - eps
        near = np.clip(pg[beyond], lo, hi)
        dn, _ = _field.trilinear(field, origin, field_h, near)
        d[beyond] = dn - np.linalg.norm(pg[beyond] - near, axis=1)
    return (-d).reshape(tuple(int(k) for k in 2 * n + 1)), n


def particle_body(particle, pos=_ZERO, quat=(1.0, 0.0, 0.0, 0.0), vel=_ZERO, angvel=_ZERO, *,
                  angmom=None, shape="levelset", spacing=None, color=None, material=None):
    """A YADE ``Body`` for ``particle`` placed in the world (not yet in ``O.bodies``).

    Parameters
    ----------
    particle : ImageParticle
    pos : (3,) float
        World position of the centroid, m.
    quat : (4,) float
        Orientation (w, x, y, z), body (principal frame) → world, unit.
    vel : (3,) float
        Centroid velocity, m/s.
    angvel : (3,) float
        Angular velocity, world frame, rad/s.
    angmom : (3,) float or None, keyword-only
        World angular momentum, kg·m²/s; None → ``R diag(I) Rᵀ ω``. YADE's aspherical
        integrator works from ``angMom``; a body with only ``angVel`` set would stop
        spinning after its first step.
    shape : {"levelset", "none"}
        ``"levelset"``: :func:`level_set_shape` (shows in the 3D view); ``"none"``: no
        shape (fastest to create; invisible).
    spacing, color :
        Passed to :func:`level_set_shape`.
    material : yade Material or None
        Attached for YADE's tools only; contacts never read it.

    Returns
    -------
    yade.wrapper.Body
        Aspherical, ``mask = 0`` (no YADE interactions), dynamic.
    """
    particle = _check_particle(particle)
    pos = _vec3("pos", pos)
    q = check_quat(np.array(quat, dtype=np.float64).reshape(-1), name="quat")
    q = q / np.linalg.norm(q)
    vel = _vec3("vel", vel)
    w = _vec3("angvel", angvel)
    if angmom is None:
        r = quat_to_matrix(q)
        angmom = r @ (particle.inertia * (r.T @ w))
    angmom = _vec3("angmom", angmom)
    b = _yw.Body()
    if shape == "levelset":
        b.shape = level_set_shape(particle, spacing=spacing, color=color)
    elif shape != "none":
        raise ValueError(f"shape must be 'levelset' or 'none', got {shape!r}")
    if material is not None:
        b.material = material
    b.aspherical = True
    b.mask = 0
    s = b.state
    s.mass = float(particle.mass)
    s.inertia = _Vector3(*particle.inertia.tolist())
    s.pos = _Vector3(*pos.tolist())
    s.refPos = s.pos
    s.ori = _Quaternion(*q.tolist())
    s.refOri = s.ori
    s.vel = _Vector3(*vel.tolist())
    s.angVel = _Vector3(*w.tolist())
    s.angMom = _Vector3(*angmom.tolist())
    return b


def _wall_axis(normal):
    n = _vec3("wall normal", normal)
    norm = float(np.linalg.norm(n))
    if norm == 0.0:
        raise ValueError("wall normal must be non-zero")
    n = n / norm
    axis = int(np.argmax(np.abs(n)))
    if abs(abs(n[axis]) - 1.0) > 1e-12:
        raise ValueError(
            f"YADE walls are planes normal to x, y or z; got normal {n.tolist()} "
            "(rotate the scene so every wall is axis-aligned)"
        )
    return axis, (1 if n[axis] > 0 else -1), n


def wall_body(point, normal, velocity=_ZERO, *, color=(0.6, 0.6, 0.6)):
    """A YADE ``Wall`` body: a plane through ``point`` with unit ``normal`` towards the grains.

    The body is kinematic (all degrees of freedom blocked); ``NewtonIntegrator`` moves
    it at the constant ``velocity`` (m/s), and it is never pushed back. ``mask = 0``.
    YADE's ``Wall`` is normal to a coordinate axis; other normals raise ``ValueError``.
    """
    axis, sense, _ = _wall_axis(normal)
    b = _yw.Body()
    b.shape = _yw.Wall(axis=axis, sense=sense, color=_Vector3(*_vec3("color", color).tolist()))
    b.mask = 0
    b.dynamic = False
    s = b.state
    s.pos = _Vector3(*_vec3("wall point", point).tolist())
    s.refPos = s.pos
    s.vel = _Vector3(*_vec3("wall velocity", velocity).tolist())
    return b


# =======================================================================================
# the host
# =======================================================================================


#: Below this many rows, states are read body by body and forces written in a plain loop:
#: for a few bodies numpy's fixed costs (a few µs a call) exceed the per-body ones.
_FEW = 32


def _written_store(n):
    """What :func:`_write` keeps of the rows YADE holds: none yet (NaN, so the first call writes all)."""
    return [[math.nan] * 3 for _ in range(n)] if n < _FEW else np.full((n, 3), np.nan)


def _write(setter, ids, values, written):
    """``setter(ids[r], tuple(values[r]))`` for each row ``r`` that differs from ``written[r]``, which is updated.

    ``written`` (:func:`_written_store`) holds the rows YADE holds; a row equal to it
    component by component (a zero of either sign equal to zero) is not rewritten. Many
    rows: one ``map`` over them, no Python loop; few: a plain loop.
    """
    if type(written) is list:
        for r, (i, f) in enumerate(zip(ids, values.tolist())):
            if f != written[r]:
                setter(i, f)
                written[r] = f
        return
    changed = np.any(values != written, axis=1)
    if changed.all():
        _consume(map(setter, ids, _rows(values)))
        written[...] = values
    elif changed.any():
        sel = changed.tolist()
        _consume(map(setter, _compress(ids, sel), _compress(_rows(values), sel)))
        written[changed] = values[changed]


def _rows(values):
    """The rows of a (n, 3) array as tuples of floats, the cheapest argument YADE's ``Vector3r`` takes:
    ``zip`` of the three columns' lists (measured: a quarter less time writing than lists of rows)."""
    return zip(*values.T.tolist())


class _KernelThread:
    """A thread that makes the contact kernel's calls, so that the calling thread can talk to YADE meanwhile.

    ``launcher(work)`` gives the ``launch`` argument of ``ContactModel._run_kernel``:
    the kernel (numba, ``nogil``) starts on this thread with the caller's numba thread
    count, ``work()`` runs on the calling thread, and the launch returns once both are
    done, raising what either raised. Only this thread calls numba's parallel kernels
    while it works (the work-queue layer takes one caller at a time). ``close()`` ends it.
    """

    def __init__(self):
        self._jobs = queue.SimpleQueue()
        self._started = queue.SimpleQueue()
        self._done = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._serve, name="idem_yade kernel", daemon=True)
        self._thread.start()

    def _serve(self):
        jobs, started, done = self._jobs, self._started, self._done
        while True:
            job = jobs.get()
            if job is None:
                return
            started.put(None)
            kernel, args, threads = job
            try:
                if numba.get_num_threads() != threads:
                    numba.set_num_threads(threads)
                kernel(*args)
            except BaseException as exc:  # re-raised in the calling thread
                done.put(exc)
            else:
                done.put(None)

    def launcher(self, work):
        def launch(kernel, args):
            self._jobs.put((kernel, args, numba.get_num_threads()))
            self._started.get()  # (blocking here lets the kernel's thread take the GIL and start)
            try:
                work()
            finally:
                exc = self._done.get()
            if exc is not None:
                raise exc
        return launch

    def close(self):
        self._jobs.put(None)
        self._thread.join()


@dataclass(frozen=True)
class HostTimings:
    """Wall-clock split of the contact steps since :meth:`YadeHost.reset_timings` (s).

    ``read`` = states from YADE to numpy, ``contact`` = the contact model, ``write`` =
    forces to YADE, ``hooks`` = the step hooks, ``steps`` counted; ``total`` = the
    whole of :meth:`YadeHost.run` (so ``O.step()`` is ``total`` minus the rest).
    Collected while :attr:`YadeHost.timing` is True.
    """

    steps: int
    read: float
    contact: float
    write: float
    hooks: float
    total: float


class YadeHost:
    """Our contact engine in a YADE simulation (``O``): grains, walls, step, replacement.

    Parameters
    ----------
    params : ContactParams, optional
        Contact law (paper Table 1 defaults).
    dt : float
        Time step, s; set as ``O.dt`` by :meth:`install`: the upper bound of the step
        (``dt_mode="adaptive"``) or the step (``"fixed"``).
    dt_mode : {"adaptive", "fixed"}, keyword-only
        The time-step rule (:mod:`idem_yade.mechanics.timestep`); the host sets ``O.dt``
        after every contact step.
    dt_safety : float, keyword-only
        In (0, 1]: the fraction of the critical step of the bodies in contact never exceeded.
    allow_large_dt : bool, keyword-only
        Run a fixed ``dt`` above the stable step (warned about) instead of refusing it.
    damping : float
        ``NewtonIntegrator.damping`` (YADE's local damping), in [0, 1).
    gravity : (3,) float
        ``NewtonIntegrator.gravity``, m/s².
    label : str or None
        Label of the ``PyRunner`` that runs :meth:`step`; None → a fresh one.
    motion : {"newton", "engine"}, keyword-only
        Who moves the grains and walls. ``"newton"`` (the default): YADE's
        ``NewtonIntegrator``, from the permanent forces the host writes. ``"engine"``: the
        standalone engine's integrator (:mod:`idem_yade.mechanics.integrator`, YADE's
        ``NewtonIntegrator`` step re-implemented, the same damping and gravity) moves them
        inside the host, which writes the new states into ``O.bodies`` every step in one
        call (``Subdomain.setStateValuesFromIds``) and leaves ``NewtonIntegrator`` out of
        ``O.engines``; in :meth:`run` that write and ``O.step()`` happen while the
        contact kernel of the same state runs on another thread. The trajectory is the
        standalone engine's (the same numba kernels), the step costs about what it costs
        standalone. What differs for a script: the grains' own forces are not written
        to ``O.forces`` (the walls' are), and YADE's ``state.angMom`` of the grains is
        brought up to date at the end of every :meth:`run` (and by :meth:`sync_yade`), not
        at every step. A grain's state changed from a script between runs is read back
        at the start of the next :meth:`run` (:meth:`pull_states` does it at once).
    mirror_every : int, keyword-only
        Motion ``"engine"``: :meth:`run` writes the states into ``O.bodies`` only when
        ``O.iter`` becomes a multiple of this (and at the end of the run, and before
        the hooks); ``O.step()`` still runs every step. 1 (the default): every step.
        More: a cheaper step (the write costs ≈ 0.7 µs a grain), YADE's view of the
        bodies that many steps apart, as a recorder's would be.

    Usage (in a script run by ``yade``)::

        host = YadeHost(ContactParams(), dt=1e-9, damping=0.2)
        bottom = host.add_wall((0, 0, 0), (0, 0, 1))
        top = host.add_wall((0, 0, 2.5e-3), (0, 0, -1), velocity=(0, 0, -0.05))
        g = host.add_particle(particle, pos=(5e-4, 5e-4, 4e-4))
        host.install()          # O.engines = [ForceResetter, PyRunner(step), NewtonIntegrator]
        O.run(1000, True)       # or host.run(1000): the same steps, less overhead
        O.forces.f(top)         # the top wall's force

    Attributes
    ----------
    model : ContactModel
        Holds the particles' shapes and the tangential histories.
    particles : dict
        YADE body id → ImageParticle of every grain.
    meta : dict
        YADE body id → free metadata dict (parent, generation, strength... for breakage).
    last : ContactResult or None
        Result of the latest contact step.
    timestep : TimeStep
        The time-step rule; ``timestep.dt`` is the step of the current ``O.dt``.
    pipeline_min_grains : int
        Motion ``"engine"``: from this many grains on, :meth:`run` writes YADE's states
        while the contact kernel runs on a second thread; below it a step is too short
        for the hand-over between threads (≈ 0.1–0.4 ms here) to pay off.
    """

    #: see the class docstring
    pipeline_min_grains = 200

    def __init__(self, params=None, *, dt=1.0e-9, damping=0.2, gravity=_ZERO, label=None, dt_mode="adaptive",
                 dt_safety=DEFAULT_SAFETY, allow_large_dt=False, motion="newton", mirror_every=1):
        if motion not in MOTIONS:
            raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
        if isinstance(mirror_every, bool) or not isinstance(mirror_every, int) or mirror_every < 1:
            raise ValueError(f"mirror_every must be a whole number of steps >= 1, got {mirror_every!r}")
        if mirror_every > 1 and motion != "engine":
            raise ValueError(f"mirror_every={mirror_every} needs motion='engine' (with 'newton' YADE moves the grains)")
        #: motion ``"engine"``: YADE's bodies get the host's states every this many steps (and at the end of a run)
        self.mirror_every = mirror_every
        #: who moves the bodies: ``"newton"`` (YADE's NewtonIntegrator) or ``"engine"`` (ours, mirrored into YADE)
        self.motion = motion
        self._engine_motion = motion == "engine"
        self._mirror_pending = False  # engine motion: our arrays are a step ahead of O.bodies
        self._yade_behind = False  # engine motion: O.bodies hold an earlier step's states (mirror_every > 1)
        self.params = ContactParams() if params is None else params
        if not isinstance(self.params, ContactParams):
            raise TypeError(f"params must be a ContactParams, got {type(self.params).__name__}")
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a finite positive time in s, got {dt!r}")
        damping = float(damping)
        if not (math.isfinite(damping) and 0.0 <= damping < 1.0):
            raise ValueError(f"damping must be in [0, 1), got {damping!r}")
        self.dt = dt
        self.timestep = TimeStep(dt, mode=dt_mode, safety=dt_safety)
        self.allow_large_dt = bool(allow_large_dt)
        self.damping = damping
        self.gravity = _vec3("gravity", gravity)
        self.label = f"idemContact{next(_LABELS)}" if label is None else str(label)
        if not self.label.isidentifier():
            raise ValueError(f"label must be a Python identifier, got {self.label!r}")
        self.model = ContactModel(self.params)
        self._fast = all(hasattr(self.model, a) for a in _FAST_ATTRS[:2])
        self.particles = {}
        self.meta = {}
        self.walls = {}  # id -> unit normal
        self._result = None
        self._fast_valid = False
        self._hooks = []  # [every, fn]
        self._detail_hooks = []  # every of the hooks that want node details
        #: work of the steps so far (:data:`idem_yade.mechanics.integrator.WORK_TERMS`, J):
        #: local-damping dissipation, gravity's and the walls' work, summed at every step
        #: from the forces written and the velocities read (the standalone engine's sums)
        self.work = np.zeros(len(WORK_TERMS))
        #: energy dissipated by Coulomb slip so far, J (the contact kernel's slip work, every step)
        self.friction = 0.0
        self._stop = False
        self._hooks_ran_at = -1
        #: added to ``O.iter`` for the step count of a resumed run (``O.iter`` cannot be set)
        self.iter_offset = 0
        self._engine = None
        self._newton = None
        self._servos = {}  # wall id -> WallServo
        self._work = {}  # wall id -> J
        self._next_dt = self.timestep.next
        self._dt_set = None
        self._sync()
        self.timing = False
        self.reset_timings()

    # ------------------------------------------------------------------ bodies
    def add_particle(self, particle, pos=_ZERO, quat=(1.0, 0.0, 0.0, 0.0), vel=_ZERO, angvel=_ZERO, *,
                     angmom=None, meta=None, **body_options):
        """Put ``particle`` into ``O.bodies`` and the contact model; returns its YADE id.

        Arguments as :func:`particle_body` (``shape``, ``spacing``, ``color``,
        ``material`` in ``body_options``); ``meta`` is kept in :attr:`meta`.
        """
        return self.add_particles([dict(particle=particle, pos=pos, quat=quat, vel=vel, angvel=angvel,
                                        angmom=angmom, meta=meta, **body_options)])[0]

    def add_particles(self, pieces, *, _replacing=None):
        """Add several grains at once (one ``O.bodies.append``); returns their ids.

        ``pieces`` is a sequence of dicts with the arguments of :meth:`add_particle`.
        """
        pieces = [dict(p) for p in pieces]
        metas = [p.pop("meta", None) for p in pieces]
        bodies = [particle_body(**p) for p in pieces]
        ids = O.bodies.append(bodies)
        # YADE 2023.02a: a permanent force set on an id beyond the force container's
        # synced size trips an assertion (ForceContainerParallel.cpp:20) at the next
        # sync; a reset that keeps permanent forces resizes the container first. It
        # also clears the non-permanent forces of this step, which only YADE-native
        # contacts of the current step would have put there.
        O.forces.reset(resetAll=False)
        if _replacing is not None:
            # a broken grain's fragments take over its tangential histories
            self.model.replace_body(_replacing, [(i, p["particle"]) for i, p in zip(ids, pieces)])
        else:
            for i, p in zip(ids, pieces):
                self.model.add_body(i, p["particle"])
        for i, p, m in zip(ids, pieces, metas):
            self.particles[i] = p["particle"]
            self.meta[i] = {} if m is None else dict(m)
        self._sync()
        return list(ids)

    def remove(self, id):
        """Erase grain ``id`` from ``O.bodies`` and from the contact model (its histories go too)."""
        id = int(id)
        if id not in self.particles:
            raise KeyError(f"no grain with YADE id {id} in this host (grains: {sorted(self.particles)})")
        O.forces.setPermF(id, _ZERO)
        O.forces.setPermT(id, _ZERO)
        self.model.remove_body(id)
        O.bodies.erase(id)
        del self.particles[id]
        del self.meta[id]
        self._sync()
        self._update_pairs()

    def replace(self, id, pieces):
        """Replace grain ``id`` by new grains in the middle of a run (breakage).

        ``O.bodies.erase(id)`` then one ``O.bodies.append``; the contact model, the
        cached states and :attr:`particles`/:attr:`meta` follow. YADE never reuses ids:
        the new grains get fresh ids and ``O.bodies[id]`` becomes None. ``pieces`` as in
        :meth:`add_particles`, placed where they were in the grain (breakage fragments):
        they inherit the tangential histories of its nodes they keep
        (:meth:`ContactModel.replace_body <idem_yade.mechanics.contact.ContactModel.replace_body>`).
        Empty ``pieces``: the grain is only erased (comminution). Returns the new ids.
        """
        id = int(id)
        if id not in self.particles:
            raise KeyError(f"no grain with YADE id {id} in this host (grains: {sorted(self.particles)})")
        if not pieces:
            self.remove(id)
            return []
        O.forces.setPermF(id, _ZERO)
        O.forces.setPermT(id, _ZERO)
        O.bodies.erase(id)
        del self.particles[id]
        del self.meta[id]
        ids = self.add_particles(pieces, _replacing=id)
        self._check_dt_bodies()
        self._update_pairs()
        return ids

    def _update_pairs(self):
        """After a replacement or removal: the pair list updated now, from the states the next step reads
        (YADE has not moved since), so that step costs about a normal one."""
        if self._states:
            if not self._engine_motion:  # (engine motion: the host's arrays are the states)
                self._read_states()
            pos, quat, _, _ = self._views
            self.model.update_pairs(pos, quat, self._wall_pos)

    def _check_dt_bodies(self):
        """Mid-run, a fixed dt above the stable step of the new bodies is logged (once per halving)."""
        ts = self.timestep
        if ts.adaptive:
            return
        dt_c = self.model.critical_timestep()
        if ts.dt_max > ts.stable(dt_c) and dt_c < 0.5 * getattr(self, "_dt_warned", math.inf):
            self._dt_warned = dt_c
            log.warning("fixed time step dt = %.4g s is above the stable time step %.4g s of the %d bodies; "
                        "running anyway", ts.dt_max, ts.stable(dt_c), len(self.particles))

    def add_wall(self, point, normal, velocity=_ZERO, **options):
        """Add a plane wall (:func:`wall_body`) to ``O.bodies`` and the model; returns its id."""
        _, _, n = _wall_axis(normal)
        b = wall_body(point, n, velocity, **options)
        i = O.bodies.append(b)
        O.forces.reset(resetAll=False)  # see add_particles
        self.model.add_wall(i, n)
        self.walls[i] = n
        self._sync()
        return i

    @classmethod
    def from_scene(cls, scene, params=None, *, shape="levelset", label=None, allow_large_dt=False, motion="newton",
                   mirror_every=1):
        """A host holding a copy of ``scene`` (an :class:`idem_yade.mechanics.scene.Scene`).

        Bodies and walls are appended to ``O.bodies`` in increasing scene id, so into an
        empty ``O.bodies`` they keep their scene ids. ``dt``, ``dt_mode``, ``dt_safety``,
        ``damping``, ``gravity`` come from the scene; ``params`` defaults to
        ``ContactParams.from_material(scene.material)``. Each grain is coloured by its
        original grain (``meta["original"]``, else its scene id;
        :func:`idem_yade.results.palette.grain_colour`, as in the renderings). Returns
        ``(host, ids)`` with ``ids`` a dict scene id → YADE id. Fixed bodies and constant
        external forces of the scene are not carried over (ValueError).
        """
        if params is None:
            params = ContactParams.from_material(scene.material)
        host = cls(params, dt=scene.dt, damping=scene.damping, gravity=scene.gravity, label=label,
                   dt_mode=scene.dt_mode, dt_safety=scene.dt_safety, allow_large_dt=allow_large_dt, motion=motion,
                   mirror_every=mirror_every)
        ids = {}
        for sid in sorted(set(scene.bodies) | set(scene.walls)):
            if sid in scene.walls:
                w = scene.walls[sid]
                ids[sid] = host.add_wall(w.point, w.normal, w.velocity)
                continue
            b = scene.bodies[sid]
            if b.fixed or np.any(b.force != 0.0) or np.any(b.torque != 0.0):
                raise ValueError(f"scene body {sid}: fixed bodies and external forces are not carried to YADE")
            ids[sid] = host.add_particle(b.particle, b.pos, b.quat, b.vel, b.angvel, angmom=b.angular_momentum(),
                                         meta=dict(b.meta), shape=shape,
                                         color=grain_colour(int(b.meta.get("original", sid))))
        return host, ids

    def _sync(self):
        """Rebuild the cached row order, YADE state objects and wall arrays after any change."""
        if hasattr(self, "_work_arr"):  # the live work account survives the rebuild
            self._work.update(zip(self._wall_list, self._work_arr.tolist()))
        if self._engine_motion and hasattr(self, "_angmom"):
            # the grains that stay keep their angular momenta (YADE's are not written every step)
            for i, L in zip(self._id_list, self._angmom.tolist()):
                b = O.bodies[i]
                if b is not None:
                    b.state.angMom = tuple(L)
        self._ids = self.model.ids
        self._id_list = [int(i) for i in self._ids]
        self._states = [O.bodies[i].state for i in self._id_list]
        self._wall_ids_arr = self.model.wall_ids
        self._wall_list = [int(i) for i in self._wall_ids_arr]
        self._wall_states = [O.bodies[i].state for i in self._wall_list]
        nb = len(self._states)
        # the permanent forces and torques last written to YADE (NaN: none yet, so the first step writes all)
        self._f_written = _written_store(nb)
        self._t_written = _written_store(nb)
        self._inv_mass = np.array([1.0 / self.particles[i].mass for i in self._id_list], dtype=np.float64)
        self._inertia = np.array([self.particles[i].inertia for i in self._id_list], dtype=np.float64).reshape(-1, 3)
        self._buf = np.zeros(13 * nb)  # positions, orientations, velocities, angular velocities, C-contiguous views
        b = self._buf
        self._views = (b[: 3 * nb].reshape(nb, 3), b[3 * nb: 7 * nb].reshape(nb, 4), b[7 * nb: 10 * nb].reshape(nb, 3),
                       b[10 * nb:].reshape(nb, 3))
        self.refresh_walls()  # (also the list of ids read each step, grains then moving walls)
        self._result = None
        self._fast_valid = False
        if self._engine_motion:
            self._angmom = np.zeros((nb, 3))
            self._fixed = np.zeros(nb, dtype=np.bool_)
            self._mirror_buf = np.zeros((nb, 13))
            self._wall_f = np.zeros((len(self._wall_list), 3))
            self.pull_states()

    def refresh_walls(self):
        """Re-read every wall's position and velocity from YADE.

        Each step reads only the positions of the walls that move (non-zero velocity
        when last read), and their velocities are constant: call this after setting a
        wall's ``state.pos`` or ``state.vel`` yourself (or use :meth:`set_wall_velocity`).
        """
        ws = self._wall_states
        work = getattr(self, "_work_arr", None)
        if work is not None and len(work) == len(self._wall_list):  # the work so far is kept (not the last _sync's)
            self._work.update(zip(self._wall_list, work.tolist()))
        self._wall_pos = np.array([s.pos.__getinitargs__() for s in ws], dtype=np.float64).reshape(len(ws), 3)
        self._wall_vel = np.array([s.vel.__getinitargs__() for s in ws], dtype=np.float64).reshape(len(ws), 3)
        self._servos = {i: sv for i, sv in self._servos.items() if i in self.walls}
        self._servo_rows = [(self._wall_list.index(i), sv, np.asarray(self.walls[i], dtype=np.float64), ws[self._wall_list.index(i)])
                            for i, sv in self._servos.items()]
        servo_rows = {r for r, *_ in self._servo_rows}
        self._moving = [(r, s) for r, s in enumerate(ws) if np.any(self._wall_vel[r] != 0.0) or r in servo_rows]
        self._moving_rows = [r for r, _ in self._moving]
        self._wall_f_written = _written_store(len(ws))
        self._work_arr = np.array([self._work.get(i, 0.0) for i in self._wall_list], dtype=np.float64)
        # one bulk read per step: the grains, then the moving walls (13 doubles each)
        self._read_ids = self._id_list + [self._wall_list[r] for r in self._moving_rows]
        self._read_struct = struct.Struct(f"{13 * len(self._read_ids)}d")

    def set_wall_velocity(self, id, velocity):
        """Set wall ``id``'s constant velocity (m/s) in YADE and in the host's wall cache."""
        id = int(id)
        if id not in self.walls:
            raise KeyError(f"no wall with YADE id {id} in this host (walls: {sorted(self.walls)})")
        O.bodies[id].state.vel = _Vector3(*_vec3("wall velocity", velocity).tolist())
        self._servos.pop(id, None)
        self.refresh_walls()

    def set_wall_target(self, id, force, *, max_speed, gain=0.1):
        """Drive wall ``id`` by a servo towards a compressive ``force`` (N) from the next step on.

        As :meth:`idem_yade.mechanics.integrator.Engine.set_wall_target`: each step the wall's
        ``state.vel`` is set along its normal to :func:`~idem_yade.mechanics.servo.servo_speed`
        of the force it received and of its contact stiffness (at most ``max_speed`` m/s,
        closing the fraction ``gain`` of the force error per step), and
        ``NewtonIntegrator`` moves it.
        Returns the :class:`~idem_yade.mechanics.servo.WallServo`.
        """
        id = int(id)
        if id not in self.walls:
            raise KeyError(f"no wall with YADE id {id} in this host (walls: {sorted(self.walls)})")
        servo = force if isinstance(force, WallServo) else WallServo(float(force), float(max_speed), float(gain))
        self._servos[id] = servo
        self.refresh_walls()
        return servo

    def wall_work(self):
        """``{wall id: work the wall has done on the grains since the host was made, J}``
        (``Σ -f_wall · v_wall dt`` over our contact steps)."""
        return {i: float(w) for i, w in zip(self._wall_list, self._work_arr)}

    @property
    def ids(self):
        """YADE ids of the grains, in the contact model's row order."""
        return list(self._id_list)

    @property
    def wall_ids(self):
        """YADE ids of the walls, in the contact model's row order."""
        return list(self._wall_list)

    # ------------------------------------------------------------------ state
    def states(self):
        """Grains' state as arrays (rows in :attr:`ids` order).

        Returns
        -------
        pos (B, 3) m, quat (B, 4) (w, x, y, z) body → world, vel (B, 3) m/s,
        angvel (B, 3) rad/s (world)
        """
        if not self._states:
            z = np.zeros((0, 3))
            return z, np.zeros((0, 4)), z.copy(), z.copy()
        if self._engine_motion:
            return tuple(a.copy() for a in self._views)
        if _READ_STATES is not None and len(self._states) >= _FEW:
            a = np.array(_READ_STATES(self._id_list), dtype=np.float64).reshape(-1, 13)
            return a[:, 0:3].copy(), a[:, [12, 9, 10, 11]], a[:, 3:6].copy(), a[:, 6:9].copy()
        a = np.array([s.pos.__getinitargs__() + s.ori.__getinitargs__() + s.vel.__getinitargs__()
                      + s.angVel.__getinitargs__() for s in self._states])
        return a[:, 0:3], a[:, 3:7], a[:, 7:10], a[:, 10:13]

    def wall_states(self):
        """Walls' ``(point (W, 3) m, velocity (W, 3) m/s)``, rows in :attr:`wall_ids` order."""
        if not self._wall_states:
            return np.zeros((0, 3)), np.zeros((0, 3))
        a = np.array([s.pos.__getinitargs__() + s.vel.__getinitargs__() for s in self._wall_states])
        return a[:, 0:3], a[:, 3:6]

    def wall_force(self, id):
        """(3,) force the grains exert on wall ``id``, N (``O.forces.f(id)``)."""
        return np.array(O.forces.f(int(id)).__getinitargs__())

    def kinetic_energy(self):
        """Translational + rotational kinetic energy of the grains, J."""
        if self._engine_motion:
            if not self._id_list:
                return 0.0
            _, quat, vel, angvel = self._views
            return _kinetic_energy(1.0 / self._inv_mass, self._inertia, quat, vel, angvel).total
        e = 0.0
        for i, s in zip(self._id_list, self._states):
            v = np.array(s.vel.__getinitargs__())
            L = np.array(s.angMom.__getinitargs__())
            r = quat_to_matrix(np.array(s.ori.__getinitargs__()))
            lb = r.T @ L
            e += 0.5 * s.mass * float(v @ v) + 0.5 * float(np.sum(lb * lb / self.particles[i].inertia))
        return e

    # ------------------------------------------------------------------ the step
    def add_hook(self, fn, *, every=1, details=True):
        """Call ``fn(host, result)`` after every ``every``-th step (breakage checks hang here).

        As in the standalone engine (:meth:`idem_yade.mechanics.integrator.Engine.run`): after
        step ``s`` with ``(s + 1) % every == 0`` has been integrated, ``fn`` gets the
        host, with YADE's states up to date, and the :class:`ContactResult` of that step,
        which then keeps its node details (``result.node_forces(id)``,
        ``result.patches(id)``). ``fn`` may call :meth:`replace`; the new grains get
        their contact forces in the very next step. Returning ``False`` stops the run
        (:meth:`request_stop`). The call happens at the start of the next contact step
        (``O.iter`` a multiple of ``every``), or at the end of :meth:`run`.
        ``details=False``: the hook does not need the node details (cheaper steps).
        """
        every = int(every)
        if every < 1:
            raise ValueError(f"every must be >= 1 step, got {every}")
        if not callable(fn):
            raise TypeError(f"hook must be callable, got {fn!r}")
        self._hooks.append((every, fn))
        if details:
            self._detail_hooks.append(every)

    def _run_hooks(self, it):
        if it == self._hooks_ran_at or it == 0:
            return
        self._hooks_ran_at = it
        for every, fn in self._hooks:
            if it % every == 0 and fn(self, self.last) is False:
                self.request_stop()

    @property
    def last(self):
        """:class:`ContactResult` of the latest contact step (None before the first)."""
        if self._result is None and self._fast_valid:  # the kernel's buffers of the last step
            m = self.model
            f = m._fpar
            self._result = ContactResult(m.ids, m._force.copy(), m._torque.copy(), m.wall_ids,
                                         m._wall_force.copy(), int(m._info[2]), int(m._info[3]),
                                         int(m._pairs.shape[0]), float(f[F_MAX_OVERLAP]),
                                         elastic_energy=float(f[F_ELASTIC]),
                                         friction_dissipation=float(f[F_DISSIPATION]),
                                         dt_critical=float(f[F_DT_CRIT]))
        return self._result

    def step(self, details=False):
        """One contact step: [due hooks], read states, compute contacts, write permanent forces.

        Called by the ``PyRunner`` that :meth:`install` puts into ``O.engines`` (before
        ``NewtonIntegrator``), or by :meth:`run` before each ``O.step()``. ``details``:
        keep the node details in :attr:`last` (also done on steps a hook will see).

        Strategy (speed): the states of all grains and the positions of the moving walls
        (the others' are constant, as every wall's velocity between
        :meth:`refresh_walls`) come from YADE in one C++ call (:func:`_bulk_state_call`),
        as one list of floats turned into an array by ``struct`` and copied into one flat
        buffer quantity by quantity (positions of all grains, then orientations, ...), so
        each quantity is a C-contiguous view. Forces go back as tuples (:func:`_rows`) to
        ``setPermF``/``setPermT`` through ``map`` (no Python loop per body), skipping
        each grain's force, each grain's torque and each wall's force that equals the
        one YADE already holds (a grain out of contact: zero, step after step). With
        fewer than ``_FEW`` grains, plain per-body reads and loops (numpy's fixed costs
        would dominate).
        Without details, the contact kernel runs without building a ContactResult
        (:attr:`last` builds it when asked), as the standalone engine does.

        With ``motion="engine"`` the step also integrates and writes the new states into
        ``O.bodies`` (:meth:`_engine_step`); ``O.step()`` then only advances the time.
        """
        if self._engine_motion:
            self._engine_step(details, None)
            if self._mirror_pending:
                self._mirror_states()
            return
        timing = self.timing
        if timing:
            t0 = time.perf_counter()
        it = O.iter + self.iter_offset
        if self._hooks:
            self._run_hooks(it)
            details = details or any((it + 1) % every == 0 for every in self._detail_hooks)
        if timing:
            t1 = time.perf_counter()
        states = self._states
        if states:
            self._read_states()
            pos, quat, vel, angvel = self._views
            wp, wv = self._wall_pos, self._wall_vel
            if timing:
                t2 = time.perf_counter()
            m = self.model
            if details or not self._fast or m._dirty:  # (after a change, compute() repacks and checks)
                self._result = m.compute(self._ids, pos, quat, vel, angvel, wp, wv, O.dt, want_details=details)
                self._fast_valid = False
                force, torque, wall_force = self._result.force, self._result.torque, self._result.wall_force
                if self._fast:  # the kernel's buffers exist once the model has packed its bodies
                    self._fast = all(hasattr(m, a) for a in _FAST_ATTRS)
            else:
                m._run_kernel(pos, quat, vel, angvel, wp if wp.shape[0] else m._F64_0x3,
                              wv if wv.shape[0] else m._F64_0x3, O.dt, True, False)
                self._result = None
                self._fast_valid = True
                force, torque, wall_force = m._force, m._torque, m._wall_force
            # the step NewtonIntegrator takes next (DESIGN.md §4), from this step's contacts
            dt = self._next_dt(m._fpar.item(F_DT_CRIT))
            if dt != self._dt_set:
                O.dt = dt
                self._dt_set = dt
            # the work of that step (damping, gravity, walls) and this contact step's slip work
            step_work(force, torque, vel, angvel, self._inv_mass, self.gravity, self.damping, dt, wall_force,
                      wv if wv.shape[0] else m._F64_0x3, self.work)
            self.friction += m._fpar.item(F_DISSIPATION)
            if timing:
                t3 = time.perf_counter()
            forces = O.forces
            # The rows go to YADE as tuples, one per body and quantity; they die at once and
            # make no reference cycles, so Python's cyclic collector is held off meanwhile:
            # it would run once every 700 new tuples, through every object of the process
            # (measured at 4,000 grains: 6.3 ms of writing a step with it, 2.2 ms without).
            gc_on = gc.isenabled()
            if gc_on:
                gc.disable()
            try:
                _write(forces.setPermF, self._id_list, force, self._f_written)
                _write(forces.setPermT, self._id_list, torque, self._t_written)
                if self._wall_list:
                    _write(forces.setPermF, self._wall_list, wall_force, self._wall_f_written)
            finally:
                if gc_on:
                    gc.enable()
            if self._moving:
                dt = O.dt
                fpar = m._fpar  # each wall's contact stiffness in fpar[N_FPAR:]
                for r, servo, n, st in self._servo_rows:
                    v = servo_speed(-float(wall_force[r] @ n), servo.force, float(fpar[N_FPAR + r]), dt,
                                    servo.max_speed, servo.gain) * n
                    if np.any(v != wv[r]):
                        st.vel = _Vector3(*v.tolist())
                        wv[r] = v
                # work of the walls on the grains: force at x_n times NewtonIntegrator's move to x_n+1
                self._work_arr -= dt * np.einsum("ij,ij->i", wall_force, wv)
        elif timing:
            t2 = t3 = time.perf_counter()
        if timing:
            self._count_times(t0, t1, t2, t3, time.perf_counter())

    def _read_states(self):
        """The grains' states into :attr:`_views` and the moving walls' positions into ``_wall_pos``, from YADE."""
        states = self._states
        pos, quat, vel, angvel = self._views
        wp = self._wall_pos
        nb = len(states)
        if _READ_STATES is not None and nb >= _FEW:
            a = np.frombuffer(self._read_struct.pack(*_READ_STATES(self._read_ids)), np.float64).reshape(-1, 13)
            g = a[:nb]
            pos[...] = g[:, 0:3]
            vel[...] = g[:, 3:6]
            angvel[...] = g[:, 6:9]
            quat[:, 0] = g[:, 12]  # YADE's (x, y, z, w) → (w, x, y, z)
            quat[:, 1:] = g[:, 9:12]
            if self._moving_rows:
                wp[self._moving_rows] = a[nb:, 0:3]
        else:
            self._buf[:] = np.fromiter(_chain([s.pos.__getinitargs__() for s in states]
                                              + [s.ori.__getinitargs__() for s in states]
                                              + [s.vel.__getinitargs__() for s in states]
                                              + [s.angVel.__getinitargs__() for s in states]), np.float64,
                                       self._buf.size)
            for r, s in self._moving:
                wp[r] = s.pos.__getinitargs__()

    # ------------------------------------------------------------------ engine motion
    def pull_states(self):
        """Motion ``"engine"``: read every grain's state (angular momentum included) and the walls' from YADE.

        The host moves the grains itself and only writes YADE's states; call this after
        changing a grain's ``state`` from a script in the middle of ``O.run()`` (before
        each :meth:`run` the host reads back, by itself, the grains YADE holds otherwise).
        With ``motion="newton"`` YADE's states are read every step and this does nothing.
        """
        if not self._engine_motion:
            return
        if self._states:
            self._read_states()
            self._angmom[...] = [s.angMom.__getinitargs__() for s in self._states]
        self.refresh_walls()
        self._mirror_pending = False

    def _pull_changed(self):
        """Before a run (engine motion): grains whose YADE state a script changed since the last write are read back."""
        if not self._states:
            return
        pos, quat, vel, angvel = self._views
        mine = np.concatenate((pos, vel, angvel, quat[:, 1:], quat[:, :1]), axis=1)
        if _READ_STATES is not None:
            yade_rows = np.array(_READ_STATES(self._id_list), dtype=np.float64).reshape(-1, 13)
        else:
            yade_rows = np.array([s.pos.__getinitargs__() + s.vel.__getinitargs__() + s.angVel.__getinitargs__()
                                  + s.ori.__getinitargs__() for s in self._states], dtype=np.float64)
        changed = np.flatnonzero(np.any(yade_rows != mine, axis=1))
        for r in changed.tolist():
            st = self._states[r]
            g = yade_rows[r]
            pos[r], vel[r], angvel[r] = g[0:3], g[3:6], g[6:9]
            quat[r, 0], quat[r, 1:] = g[12], g[9:12]
            self._angmom[r] = st.angMom.__getinitargs__()

    def sync_yade(self):
        """Motion ``"engine"``: write the grains' angular momenta into YADE's states (the rest is written every step).

        Done at the end of every :meth:`run` and before a change of bodies; call it
        before reading ``state.angMom`` in the middle of ``O.run()``, or saving with
        ``O.save`` then. Nothing to do with ``motion="newton"``.
        """
        if not self._engine_motion:
            return
        if self._mirror_pending:
            raise RuntimeError("sync_yade() in the middle of a step")  # pragma: no cover (not reachable from the API)
        if self._yade_behind:
            self._mirror_states()
        for st, L in zip(self._states, _rows(self._angmom)):
            st.angMom = L

    def _mirror_states(self):
        """Engine motion: the grains' states (one call), the moving walls' positions and velocities and the walls'
        forces into YADE, and ``O.dt`` = the step the states were integrated with."""
        nb = len(self._states)
        if nb:
            pos, quat, vel, angvel = self._views
            b = self._mirror_buf
            b[:, 0:3] = pos
            b[:, 3:6] = vel
            b[:, 6:9] = angvel
            b[:, 9:12] = quat[:, 1:]
            b[:, 12] = quat[:, 0]
            if _WRITE_STATES is not None and nb >= _FEW:
                _WRITE_STATES(self._id_list, b.ravel().tolist())
            else:
                for st, row in zip(self._states, b.tolist()):
                    st.pos = row[0:3]
                    st.vel = row[3:6]
                    st.angVel = row[6:9]
                    st.ori = _Quaternion(row[12], row[9], row[10], row[11])
        if self._moving:
            wp, wv = self._wall_pos, self._wall_vel
            for r, st in self._moving:
                st.pos = tuple(wp[r].tolist())
                st.vel = tuple(wv[r].tolist())
        if self._wall_list:
            _write(O.forces.setPermF, self._wall_list, self._wall_f, self._wall_f_written)
        if O.dt != self._dt_set:
            O.dt = self._dt_set
        self._mirror_pending = False
        self._yade_behind = False

    def _mirror_step(self, force=False):
        """Engine motion, in :meth:`run`: the pending states into YADE (if the iteration they are of is a multiple of
        :attr:`mirror_every`, or ``force``), then ``O.step()`` (YADE's iteration and time)."""
        k = self.mirror_every
        if force or k == 1 or (O.iter + 1 + self.iter_offset) % k == 0:
            self._mirror_states()
        else:
            if O.dt != self._dt_set:
                O.dt = self._dt_set
            self._mirror_pending = False
            self._yade_behind = True
        O.step()

    def _engine_step(self, details, pipe):
        """Engine motion: [due hooks], the contact step of the host's states, then their integration (a step ahead
        of YADE until :meth:`_mirror_states`).

        ``pipe`` (:class:`_KernelThread`, in :meth:`run`): the contact kernel runs on it while
        this thread writes the previous step's states into YADE and calls ``O.step()``;
        None: those happen first (a step with details, a hook, the first step, ``O.run()``).
        The order of the standalone engine's step (:meth:`idem_yade.mechanics.integrator.Engine.step`):
        contacts, the step from the critical one, integration, then the walls (servo,
        work, motion).
        """
        timing = self.timing
        if timing:
            t0 = time.perf_counter()
        it = O.iter + self.iter_offset + (1 if self._mirror_pending else 0)
        if self._hooks:
            if (self._mirror_pending and it != self._hooks_ran_at and it != 0
                    and any(it % every == 0 for every, _ in self._hooks)):
                self._mirror_step(force=True)  # the hooks see YADE at this step
            self._run_hooks(it)
            details = details or any((it + 1) % every == 0 for every in self._detail_hooks)
        if timing:
            t1 = time.perf_counter()
        m = self.model
        pos, quat, vel, angvel = self._views
        wp, wv = self._wall_pos, self._wall_vel
        wpk = wp if wp.shape[0] else m._F64_0x3
        wvk = wv if wv.shape[0] else m._F64_0x3
        dt_in = self._dt_set  # the step that brought the bodies here (the springs' increment)
        if self._states:
            fast = not details and self._fast and not m._dirty
            if not (fast and pipe is not None) and self._mirror_pending:
                self._mirror_step()
            if timing:
                t2 = time.perf_counter()
            if not fast:
                self._result = m.compute(self._ids, pos, quat, vel, angvel, wp, wv, dt_in, want_details=details)
                self._fast_valid = False
                force, torque, wall_force = self._result.force, self._result.torque, self._result.wall_force
                if self._fast:
                    self._fast = all(hasattr(m, a) for a in _FAST_ATTRS)
            else:
                m._run_kernel(pos, quat, vel, angvel, wpk, wvk, dt_in, True, False,
                              launch=pipe.launcher(self._mirror_step) if self._mirror_pending else None)
                self._result = None
                self._fast_valid = True
                force, torque, wall_force = m._force, m._torque, m._wall_force
            dt = self._next_dt(m._fpar.item(F_DT_CRIT))
            self.friction += m._fpar.item(F_DISSIPATION)
            _integrate_kernel(pos, quat, vel, angvel, self._angmom, self._inv_mass, self._inertia, self._fixed,
                              force, torque, self.gravity, self.damping, dt, wall_force if wp.shape[0] else wpk,
                              wvk, self.work)
            if timing:
                t3 = time.perf_counter()
        else:
            if self._mirror_pending:
                self._mirror_step()
            dt = self._dt_set
            wall_force = np.zeros_like(wp)
            if timing:
                t2 = t3 = time.perf_counter()
        if self._moving:
            fpar = m._fpar  # each wall's contact stiffness in fpar[N_FPAR:]
            for r, servo, n, st in self._servo_rows:
                wv[r] = servo_speed(-float(wall_force[r] @ n), servo.force, float(fpar[N_FPAR + r]), dt,
                                    servo.max_speed, servo.gain) * n
            # work of the walls on the grains: force at x_n times the move to x_n+1
            self._work_arr -= dt * np.einsum("ij,ij->i", wall_force, wv)
            wp += wv * dt
        if wp.shape[0]:
            self._wall_f[...] = wall_force
        self._dt_set = dt
        self._mirror_pending = True
        if timing:
            self._count_times(t0, t1, t2, t3, time.perf_counter())

    def _count_times(self, t0, t1, t2, t3, t4):
        """Add one step's parts to :meth:`timings`: hooks t0–t1, read t1–t2, contact t2–t3, write t3–t4."""
        c = self._t
        c[0] += 1
        c[1] += t2 - t1
        c[2] += t3 - t2
        c[3] += t4 - t3
        c[4] += t1 - t0

    def timings(self):
        """:class:`HostTimings` of the steps since :meth:`reset_timings`, while :attr:`timing` was on."""
        return HostTimings(*self._t)

    def reset_timings(self):
        self._t = [0, 0.0, 0.0, 0.0, 0.0, 0.0]

    # ------------------------------------------------------------------ engines and runs
    def install(self, extra_engines=(), *, collider=None):
        """Set ``O.dt`` and ``O.engines``; returns the engine list.

        A fixed ``dt`` above the stable step of the grains (``dt_safety`` × the bound
        :meth:`ContactModel.critical_timestep
        <idem_yade.mechanics.contact.ContactModel.critical_timestep>`) is refused here
        (ValueError with both numbers), before the first step, unless ``allow_large_dt``.

        ``O.engines`` = ForceResetter, [InsertionSortCollider], our PyRunner,
        NewtonIntegrator (not with ``motion="engine"``: the host moves the bodies), then
        ``extra_engines``. The ``PyRunner`` (``iterPeriod=1,
        initRun=True``, label :attr:`label`) calls :meth:`step` through a name in
        ``__main__``; ``NewtonIntegrator`` gets the damping and gravity (label
        ``label + "Newton"``). The collider (``collider=True``) only gives the bodies
        bounds, for the 3D view and YADE's tools: with ``mask = 0`` it makes no
        interaction, and with a Verlet distance of 5 % of the smallest grain's bounding
        radius it seldom runs (its cost was not measurable, docs/yade.md). ``collider=None``:
        a collider with ``motion="newton"``, none with ``"engine"`` (YADE's collider needs
        ``NewtonIntegrator`` in ``O.engines`` for its Verlet distance; without a collider
        the bodies have no bounds, which the 3D view does not need).
        """
        if collider is None:
            collider = not self._engine_motion
        elif collider and self._engine_motion:
            raise ValueError("collider=True needs motion='newton': YADE's collider looks for NewtonIntegrator "
                             "in O.engines, which motion='engine' leaves out")
        setattr(__main__, self.label, self.step)
        self._engine = _yw.PyRunner(iterPeriod=1, initRun=True, command=f"{self.label}()", label=self.label)
        self._newton = _yw.NewtonIntegrator(damping=self.damping, gravity=_Vector3(*self.gravity.tolist()),
                                            label=self.label + "Newton")
        engines = [_yw.ForceResetter()]
        if collider:
            radii = [p.bounding_radius for p in self.particles.values()]
            skin = 0.05 * min(radii) if radii else 1e-6
            engines.append(_yw.InsertionSortCollider([_yw.Bo1_LevelSet_Aabb(), _yw.Bo1_Wall_Aabb()],
                                                     verletDist=skin, label=self.label + "Collider"))
        dt_c = self.model.critical_timestep()
        self.timestep.check_start(dt_c, what=f"the {len(self.particles)} grains", allow=self.allow_large_dt)
        O.dt = self.timestep.dt
        self._dt_set = O.dt
        if self._engine_motion:
            self._newton = None
            self.pull_states()
        O.engines = engines + [self._engine] + ([] if self._newton is None else [self._newton]) + list(extra_engines)
        return O.engines

    def request_stop(self):
        """Stop after the current step: ends :meth:`run` and pauses ``O.run()``."""
        self._stop = True
        O.pause()

    def run(self, n_steps, *, want_details=False):
        """Run ``n_steps`` steps (or until :meth:`request_stop`) from a Python loop; returns steps done.

        Each iteration calls :meth:`step` then ``O.step()`` with our ``PyRunner`` off;
        the other engines (``NewtonIntegrator``, progress and check ``PyRunner``s) run
        inside ``O.step()`` as usual. The trajectory is the one ``O.run(n_steps)`` gives,
        bit for bit, with about 15 µs less per step (docs/yade.md). ``want_details``:
        the last step's :attr:`last` keeps its node details.
        """
        if self._engine is None:
            raise RuntimeError("call install() before run()")
        n_steps = int(n_steps)
        if self._engine_motion:
            return self._run_engine(n_steps, want_details)
        self._stop = False
        self._engine.dead = True
        step = self.step
        o_step = O.step
        done = 0
        t_start = time.perf_counter()
        try:
            last = n_steps - 1
            while done < n_steps and not self._stop:
                step(want_details and done == last)
                o_step()
                done += 1
        finally:
            self._engine.dead = False
        if self._hooks and not self._stop:
            self._run_hooks(O.iter + self.iter_offset)
        if self.timing:
            self._t[5] += time.perf_counter() - t_start
        return done


    def _run_engine(self, n_steps, want_details):
        """:meth:`run` with ``motion="engine"``: each step's contact kernel runs on a second thread while this one
        writes the previous step's states into YADE and calls ``O.step()``; the last states are written at the end,
        with the angular momenta. The same trajectory as :meth:`step` from ``O.run()``, bit for bit."""
        self._stop = False
        self._engine.dead = True
        self._pull_changed()
        pipe = (_KernelThread() if n_steps > 1 and len(self._states) >= self.pipeline_min_grains and self._fast
                else None)
        done = 0
        t_start = time.perf_counter()
        try:
            last = n_steps - 1
            step = self._engine_step
            while done < n_steps and not self._stop:
                step(want_details and done == last, pipe)
                done += 1
            if self._mirror_pending:
                self._mirror_step(force=True)
        finally:
            self._engine.dead = False
            if pipe is not None:
                pipe.close()
        self.sync_yade()
        if self._hooks and not self._stop:
            self._run_hooks(O.iter + self.iter_offset)
        if self.timing:
            self._t[5] += time.perf_counter() - t_start
        return done


# =======================================================================================
# the host of idem_yade.simulation, and the scripts' driver
# =======================================================================================


class YadeSimHost(HostBase):
    """The :class:`idem_yade.hosts.base.Host` protocol over a :class:`YadeHost` (YADE's ``O``).

    :class:`idem_yade.simulation.Simulation` runs its loop (advance, record, check
    breakage, replace) over this exactly as over
    :class:`idem_yade.hosts.standalone.StandaloneHost`. The scene is copied into ``O.bodies``
    (:meth:`YadeHost.from_scene`, so YADE ids = scene ids in an empty ``O``) and the
    engines are installed; ``advance`` runs :meth:`YadeHost.run`.

    Parameters
    ----------
    scene : idem_yade.mechanics.scene.Scene
    params : ContactParams or None
    shape : {"levelset", "none"}
        Grain shapes in YADE (for the 3D view).
    top_wall, bottom_wall : int or None
        YADE ids; None → the scene's :attr:`~idem_yade.mechanics.scene.Scene.top_wall` and
        ``bottom_wall`` (else the second and first wall in id order, as ``StandaloneHost``).
    allow_overlap : bool
        Start even if grains overlap each other or walls deeper than
        ``overlap_tolerance`` (otherwise ValueError naming the pairs and depths, as the
        standalone engine).
    overlap_tolerance : float or None
        m; None → a hundredth of the smallest voxel.
    allow_large_dt : bool
        Run a fixed ``scene.dt`` above the stable step instead of refusing it
        (:meth:`YadeHost.install`).
    motion : {"newton", "engine"}
        Who moves the grains (:class:`YadeHost`): YADE's ``NewtonIntegrator``, or the
        standalone engine's integrator inside the host, mirrored into YADE.
    mirror_every : int
        Motion ``"engine"``: the states go into ``O.bodies`` every this many steps and at
        the end of every :meth:`advance` (:class:`YadeHost`).
    """

    def __init__(self, scene, *, params=None, shape="levelset", top_wall=None, bottom_wall=None, allow_overlap=False,
                 overlap_tolerance=None, allow_large_dt=False, motion="newton", mirror_every=1):
        if len(O.bodies):
            raise ValueError(f"YadeSimHost needs an empty O.bodies (it holds {len(O.bodies)}): call O.reset() first")
        self.host, self.ids = YadeHost.from_scene(scene, params, shape=shape, allow_large_dt=allow_large_dt,
                                                  motion=motion, mirror_every=mirror_every)
        self.shape = shape
        self.host.install()
        top, bottom = scene.loading_walls()  # the scene's named walls, else the legacy order
        self.top_wall = (None if top is None else self.ids[top]) if top_wall is None else int(top_wall)
        self.bottom_wall = (None if bottom is None else self.ids[bottom]) if bottom_wall is None else int(bottom_wall)
        self.time_offset = 0.0
        self._check_overlaps(allow_overlap, overlap_tolerance)
        self._initial = initial_of(self.bodies())
        self._top_start = None
        if self.top_wall is not None:
            self._top_start = np.array(O.bodies[self.top_wall].state.pos.__getinitargs__())

    def _check_overlaps(self, allow_overlap, tolerance):
        """The standalone engine's start-up check: no grain in another or in a wall (the time step: :meth:`YadeHost.install`)."""
        h = self.host
        m = h.model
        tol = overlap_tolerance(h.particles.values(), tolerance)
        pos, quat, _, _ = h.states()
        wall_pos, _ = h.wall_states()
        refuse_overlaps(m.overlaps(m.ids, pos, quat, wall_pos if wall_pos.shape[0] else None, tolerance=tol), tol,
                        allow_overlap=allow_overlap)

    # ------------------------------------------------------------------ checkpoints
    def get_state(self):
        """The host's whole state for a checkpoint: grains (particles, YADE states, meta), walls, model, offsets.

        Read from YADE exactly (``Vector3``/``Quaternion`` components as doubles), rows in
        the contact model's order; ``next_id`` is the id ``O.bodies`` gives next.
        """
        h = self.host
        h.sync_yade()
        bodies = []
        for i, s in zip(h._id_list, h._states):
            bodies.append(dict(id=i, particle=h.particles[i], pos=np.array(s.pos.__getinitargs__()),
                               quat=np.array(s.ori.__getinitargs__()), vel=np.array(s.vel.__getinitargs__()),
                               angvel=np.array(s.angVel.__getinitargs__()),
                               angmom=np.array(s.angMom.__getinitargs__()), meta=dict(h.meta[i])))
        walls = [dict(id=i, point=np.array(s.pos.__getinitargs__()), normal=np.array(h.walls[i]),
                      velocity=np.array(s.vel.__getinitargs__())) for i, s in zip(h._wall_list, h._wall_states)]
        return {
            "kind": "yade", "step": int(self.step), "time": float(self.time), "dt": float(O.dt),
            "bodies": bodies, "walls": walls, "next_id": len(O.bodies), "iter_offset": int(self.step),
            "time_offset": float(self.time), "top_wall": self.top_wall, "bottom_wall": self.bottom_wall,
            "top_start": self._top_start, "initial": dict(self._initial), "params": h.params,
            "damping": h.damping, "gravity": np.array(h.gravity), "hooks_ran_at": int(h._hooks_ran_at),
            "dt_max": float(h.dt), "timestep": h.timestep, "dt_set": h._dt_set, "allow_large_dt": h.allow_large_dt,
            "dt_warned": getattr(h, "_dt_warned", None),
            "work": h.work.copy(), "friction": float(h.friction),
            # the walls' controls and work (an oedometer's servo and its work account)
            "servos": dict(h._servos), "wall_work": h.wall_work(),
            "model": h.model.get_state(), "motion": h.motion, "mirror_every": h.mirror_every,
        }

    @classmethod
    def from_state(cls, state, *, shape="levelset"):
        """The host of :meth:`get_state`'s state in an empty ``O``: the same ids, states bit for bit, the step count
        and time as offsets (``O.iter`` and ``O.time`` cannot be set: the time goes on to round-off)."""
        if state.get("kind") != "yade":
            raise ValueError(f"this checkpoint's host is {state.get('kind')!r}, not YADE")
        if len(O.bodies):
            raise ValueError(f"resuming needs an empty O.bodies (it holds {len(O.bodies)}): call O.reset() first")
        self = object.__new__(cls)
        ts = state["timestep"]
        h = YadeHost(state["params"], dt=state["dt_max"], damping=state["damping"], gravity=state["gravity"],
                     dt_mode=ts.mode, dt_safety=ts.safety, allow_large_dt=True,  # dt was checked at the start
                     motion=state.get("motion", "newton"), mirror_every=state.get("mirror_every", 1))
        walls = {w["id"]: w for w in state["walls"]}
        bodies = {b["id"]: b for b in state["bodies"]}
        for i in range(int(state["next_id"])):
            if i in walls:
                w = walls[i]
                got = h.add_wall(w["point"], w["normal"], w["velocity"])
            elif i in bodies:
                b = bodies[i]
                got = h.add_particle(b["particle"], b["pos"], b["quat"], b["vel"], b["angvel"], angmom=b["angmom"],
                                     meta=b["meta"], shape=shape,
                                     color=grain_colour(int(b["meta"].get("original", i))))
            else:  # an id erased during the run (a grain that broke): YADE never reuses ids
                got = O.bodies.append(_yw.Body())
                O.bodies.erase(got)
            if got != i:
                raise RuntimeError(f"YADE gave id {got} where the checkpoint has {i}")
        for b in state["bodies"]:  # exactly as saved (particle_body normalises the quaternion)
            s = O.bodies[b["id"]].state
            s.pos = _Vector3(*b["pos"].tolist())
            s.ori = _Quaternion(*b["quat"].tolist())
            s.vel = _Vector3(*b["vel"].tolist())
            s.angVel = _Vector3(*b["angvel"].tolist())
            s.angMom = _Vector3(*b["angmom"].tolist())
        for w in state["walls"]:
            s = O.bodies[w["id"]].state
            s.pos = _Vector3(*w["point"].tolist())
            s.vel = _Vector3(*w["velocity"].tolist())
        h._servos = {int(i): sv for i, sv in (state.get("servos") or {}).items()}
        h._work = {int(i): float(w) for i, w in (state.get("wall_work") or {}).items()}
        h._work_arr = np.array([h._work.get(i, 0.0) for i in h._wall_list], dtype=np.float64)
        h.refresh_walls()
        h.timestep = ts  # the rule as it was (its step in force, its range)
        h._next_dt = ts.next
        h.install()
        h.allow_large_dt = bool(state["allow_large_dt"])
        if state.get("dt_warned") is not None:
            h._dt_warned = state["dt_warned"]
        O.dt = state["dt"]
        h._dt_set = state["dt_set"]
        h.iter_offset = int(state["iter_offset"])
        h._hooks_ran_at = int(state["hooks_ran_at"])
        if "work" in state:  # the energy account's sums (issue 12)
            h.work = np.array(state["work"], dtype=np.float64)
            h.friction = float(state["friction"])
        h.model.set_state(state["model"])
        self.host = h
        self.ids = {i: i for i in bodies}
        self.shape = shape
        self.top_wall, self.bottom_wall = state["top_wall"], state["bottom_wall"]
        self.time_offset = float(state["time_offset"])
        self._initial = dict(state["initial"])
        self._top_start = None if state["top_start"] is None else np.array(state["top_start"], dtype=np.float64)
        return self

    def top_displacement(self):
        """Travel of the top wall into the domain since the host was made, m."""
        if self.top_wall is None:
            return float("nan")
        p = np.array(O.bodies[self.top_wall].state.pos.__getinitargs__())
        return float(np.dot(p - self._top_start, self.host.walls[self.top_wall]))

    @property
    def step(self):
        return O.iter + self.host.iter_offset

    @property
    def time(self):
        return O.time + self.time_offset

    @property
    def dt(self):
        """The step in force (``O.dt``), s."""
        return float(O.dt)

    def dt_range(self):
        """``(smallest, largest)`` step since the last call, s."""
        return self.host.timestep.take_range()

    def advance(self, n, *, want_details):
        self.host.run(int(n), want_details=want_details)

    def contacts(self):
        return self.host.last

    def bodies(self):
        h = self.host
        particles, meta = h.particles, h.meta
        return [BodyView(i, particles[i], p, q, v, w, meta[i])
                for i, p, q, v, w in zip(h.ids, *(list(a) for a in h.states()))]

    def particles(self):
        return dict(self.host.particles)

    def kinetic_energy(self):
        """Kinetic energy of the grains, J: from one bulk read of their states, no body views."""
        h = self.host
        if not h.ids:
            return 0.0
        pos, quat, vel, angvel = h.states()
        return _kinetic_energy(1.0 / h._inv_mass, h._inertia, quat, vel, angvel).total

    @property
    def model(self):
        """The host's :class:`~idem_yade.mechanics.contact.ContactModel`."""
        return self.host.model

    def _work(self):
        return self.host.work.copy()

    def _friction(self):
        return self.host.friction

    def replace(self, parent_id, fragments):
        """Replace a grain by its fragments, each in its original grain's colour (as the parent);
        with none (comminution) the grain is only erased."""
        original = int(self.host.meta[parent_id].get("original", parent_id))
        pieces = [dict(f, shape=self.shape, color=grain_colour(int((f.get("meta") or {}).get("original", original))))
                  for f in fragments]
        return self.host.replace(parent_id, pieces)

    def set_wall_velocity(self, id, velocity):
        """Move wall ``id`` (YADE id) at ``velocity`` (3-vector, m/s) from the next step on."""
        self.host.set_wall_velocity(id, velocity)

    def set_wall_target(self, id, force, *, max_speed, gain=0.1):
        """Servo wall ``id`` towards a compressive ``force`` (N); see :meth:`YadeHost.set_wall_target`."""
        return self.host.set_wall_target(id, force, max_speed=max_speed, gain=gain)

    def wall_work(self):
        """``{wall id: work done on the grains since the start, J}``."""
        return self.host.wall_work()

    def wall_state(self):
        """``(ids, point (W, 3), normal (W, 3), velocity (W, 3), force (W, 3))`` of the walls, in id order."""
        ids = sorted(self.host.walls)
        pos, vel = self.host.wall_states()
        rows = [self.host.wall_ids.index(i) for i in ids]
        force = np.array([self.host.wall_force(i) for i in ids]).reshape(-1, 3)
        normal = np.array([self.host.walls[i] for i in ids]).reshape(-1, 3)
        return ids, pos[rows], normal, vel[rows], force
