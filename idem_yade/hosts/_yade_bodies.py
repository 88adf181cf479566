"""YADE's side of the bodies: level-set shapes and bodies from particles, walls, and the bulk traffic of their states.

Contract: private to :mod:`idem_yade.hosts.yade_host`, which re-exports the public names
(import them from there); imported only inside the ``yade`` executable. Builds YADE
``LevelSet`` shapes and bodies from :class:`~idem_yade.particles.particle.ImageParticle`
(SI units; YADE's level set is negative inside and x-first), wall bodies, the one-call
bulk reads and writes of many bodies' states, and the thread that runs the contact
kernel while the calling thread talks to YADE.
"""

from __future__ import annotations

import collections
import itertools
import logging
import math
import queue
import threading
from dataclasses import dataclass

import numba
import numpy as np

from yade import wrapper as _yw
from yade import Quaternion as _Quaternion, Vector3 as _Vector3, Vector3i as _Vector3i

from ..particles import field as _field
from ..particles.frames import check_quat, quat_to_matrix
from ..particles.particle import ImageParticle
from ..mechanics.scene import _vec3

log = logging.getLogger(__name__)

_ZERO = (0.0, 0.0, 0.0)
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


# ---------------------------------------------------------------------------------------
# what the host's loop keeps of the rows YADE holds, and its timings
# ---------------------------------------------------------------------------------------


#: Below this many rows, states are read body by body and forces written in a plain loop:
#: for a few bodies numpy's fixed costs (a few µs a call) exceed the per-body ones.
_FEW = 32


def _written_store(n):
    """What :func:`_write` keeps of the rows YADE holds: none yet (NaN, so the first call writes all)."""
    return [[math.nan] * 3 for _ in range(n)] if n < _FEW else np.full((n, 3), np.nan)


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


def _states_kinetic_energy(states, inertias):
    """Translational + rotational kinetic energy, J, of YADE ``State`` objects (``states``) whose
    principal moments are ``inertias`` ((3,) kg·m² each), from their ``vel``, ``angMom`` and ``ori``."""
    e = 0.0
    for s, inertia in zip(states, inertias):
        v = np.array(s.vel.__getinitargs__())
        L = np.array(s.angMom.__getinitargs__())
        lb = quat_to_matrix(np.array(s.ori.__getinitargs__())).T @ L
        e += 0.5 * s.mass * float(v @ v) + 0.5 * float(np.sum(lb * lb / inertia))
    return e
