"""Node-to-surface contacts of image-based particles with each other and with plane walls (paper §2.1.2–2.1.3, Eqs. 1, 4–9).

Contract: :class:`ContactModel` holds the particles (shape only) and the tangential
spring histories; every call of :meth:`ContactModel.compute` takes the bodies' world
state as arrays and returns a frozen :class:`ContactResult` with the force and torque
on each body, the force received by each wall and, on request, the node forces and
contact patches that breakage needs. Units are SI; everything returned is in the
world frame.

The law (docs/design.md §4), for a node ``p`` of body ``j`` and the field ``D_i`` of body
``i`` (``D > 0`` inside):

- overlap ``δ = D_i(p) > 0``, read from ``i``'s field re-distanced near its surface
  (:func:`idem_yade.particles.field.redistance`: the smoothed field over its median
  gradient magnitude there, so that ``|∇D_i| = 1`` within a few % and ``δ`` is the true
  depth; the surface, its zero level, does not move);
  contact normal ``n = -∇D_i/|∇D_i|`` (outward of ``i``, Eq. 1);
- node stiffnesses ``k_n = K_n w_p / 2`` and ``k_s = K_s w_p / 2``, with the node's weight
  ``w_p = a_p / a_ref`` (``stiffness="per_area"``, the default): ``a_p`` the node's share
  of the surface area (:func:`node_areas`), ``a_ref`` the area per node at the reference
  sampling (:data:`REFERENCE_NODE_AREA`: 2-voxel spacing on a 48-voxel, 0.75 mm grain,
  where Table 1's K is reproduced), so that a contact's force–overlap law does not
  depend on the node spacing or the image resolution; ``w_p = 1`` with
  ``stiffness="per_node"`` (the paper's K per penetrating node). The halving: both
  directions are evaluated (nodes of ``j`` in ``i`` and nodes of ``i`` in ``j``), each
  sees the whole overlap, so each carries half, and the pair has Eq. 4's stiffness
  whichever body's nodes see it. Against a wall (one direction) ``k = K w_p``;
- normal force on ``j``: ``F_n = -∇(½ k_n δ²) = k_n δ |∇D_i| n`` (Eq. 5, ``|∇D_i| ≈ 1``),
  ``-F_n`` on ``i`` at the same point: the gradient of the spring's potential, so the
  elastic energy booked is the work the forces did and a collision without friction
  or damping keeps its kinetic energy (a wall's depth has ``|∇| = 1`` exactly: one law);
- relative velocity at ``p`` including rotation (Eq. 7),
  ``v = (v_j + ω_j × (p - x_j)) - (v_i + ω_i × (p - x_i))``, tangential part
  ``v_t = v - (v·n) n``;
- tangential force: the history ``F_t`` of this (pair, node) is first turned with the
  contact frame, keeping its magnitude — by the rotation that takes the previous normal
  onto ``n`` (the tilt, Eq. 6) and about ``n`` by ``dt n·(ω_i + ω_j)/2`` (the spin, as
  YADE's ``ScGeom``) — then ``F_t ← F_t - k_s v_t dt``, then capped at ``μ |F_n|``
  (Coulomb); a node that leaves contact forgets its history;
- torques about the centroids (Eqs. 8–9): ``(p - x_j) × F`` on ``j``, ``-(p - x_i) × F``
  on ``i``;
- energies (for the energy account): the elastic energy of the springs,
  ``Σ ½ k_n δ² + |F_t|² / (2 k_s)``, and the work of Coulomb slip during the step,
  ``Σ μ|F_n| (|F_t,trial| − μ|F_n|) / k_s`` over the slipping nodes (J).

Walls are planes: a node behind a wall's plane penetrates by its depth, the normal is the
wall's, the same law applies with the wall's velocity and friction ``mu_wall``.

What the per-area law resolves (measured, tests/test_contact.py and
benchmarks/bench_convergence.py): ``Σ_p k_p δ_p`` is a quadrature of ``(K/a_ref) ∫ δ dA``,
exact once a contact's patch spans several nodes — a 0.75 mm sphere pressed 10–20 µm
deep gives the same force within 2–3 % at 1-, 2- and 4-voxel spacings and at 48 and 96
voxels. A patch smaller than one node's share (a few µm of overlap at 4-voxel spacing) is
carried by one or two nodes standing for their whole share, so it is stiffer than the
area law; a node spacing given in metres (the set-ups' ``node_spacing``) keeps that error
the same at every image resolution. Between grains the depth is read from the
re-distanced field: the smoothed field alone has a gradient of about 0.9 near a voxel
surface at every resolution, and read a grain–grain overlap about 10 % short, with an
elastic energy ``½ k D²`` that was not the potential of its force ``k D n`` (issue 27;
benchmarks/bench_overlap.py gives the numbers before and after).

A fragment (:meth:`ContactModel.replace_body`) inherits the tangential histories of the
parent's nodes it keeps, and its share of the histories of the neighbours' nodes that
touched the parent where the fragment now is.

Time step (docs/design.md §4): every step also gives each body's summed node stiffness
``k_b = Σ max(k_n, k_s)`` over the springs acting on it, and the critical step
``dt_c = min_b sqrt(m_b* / k_b)`` of the bodies in contact, with
``m_b* = (1/m_b + R_b²/I_min,b)⁻¹`` the smallest effective mass of a spring at the
body's bounding radius (translation and rotation together).
:mod:`idem_yade.mechanics.timestep` turns it into the step the hosts integrate with.

Strategy (speed): the whole narrow phase of one step is one numba call over packed
arrays (all bodies' nodes concatenated, all fields in one pool). Candidate pairs come
from bounding spheres with a Verlet skin and are rebuilt only when some body or wall has
moved or turned by more than half the skin; each body's nodes are grouped in small
clusters (bounding spheres in the body frame), and a cluster is only visited when its
sphere can reach the other body's surface — tested on the other body's distance field
with its Lipschitz bound, or on the wall plane.
"""


from __future__ import annotations

import logging
import math

import numba
import numpy as np

from ..particles.particle import ImageParticle
from ._contact_kernel import (_BAD_BODY, _BAD_WALL, _NO_STAMP, _REBUILD, B_MOMENT, B_STRENGTH, B_VOLUME, CRIT_NONE,
                              CRIT_TRESCA, CRIT_VON_MISES, F_DISSIPATION, F_DT_CRIT, F_ELASTIC, F_MAX_OVERLAP,
                              F_RATIO, N_FPAR, _contact_kernel, _contact_kernel_parallel, criterion_ratios)
from ._contact_law import (REFERENCE_NODE_AREA, STIFFNESS_LAWS, ContactParams, ContactPatches, ContactResult,
                           NodeForces, Overlap, coordination_number, critical_timestep, effective_mass, node_areas,
                           spot_link_distance)
from ._contact_pairs import _F64, _PairLists, _Geometry, _as_rows, _fragment_pose, _inherit_histories

__all__ = [
    "REFERENCE_NODE_AREA",
    "STIFFNESS_LAWS",
    "ContactParams",
    "ContactModel",
    "ContactResult",
    "ContactPatches",
    "NodeForces",
    "Overlap",
    "critical_timestep",
    "coordination_number",
    "effective_mass",
    "node_areas",
    "spot_link_distance",
]

log = logging.getLogger(__name__)

#: Default :attr:`ContactModel.parallel_pairs`.
PARALLEL_PAIRS = 1500


# the model
# =======================================================================================


class ContactModel(_PairLists):
    """Contacts between image-based particles and plane walls, with tangential histories.

    Parameters
    ----------
    params : ContactParams, optional
        Contact law parameters (Table 1 defaults).
    leaf_size : int, keyword-only
        Nodes per cluster of the node prefilter (speed only, not results).

    Usage (one host step)::

        model = ContactModel(ContactParams())
        model.add_body(7, particle); model.add_wall(100, normal=(0, 0, 1))
        ids = model.ids                      # row order; same object until bodies change
        res = model.compute(ids, pos, quat, vel, angvel, wall_pos, wall_vel, dt)
        res.force, res.torque, res.wall_force
        # per-step fast path (rows in model.ids order, float64 C arrays; buffers reused):
        force, torque, wall_force = model.compute_forces(pos, quat, vel, angvel, wall_pos, wall_vel, dt)
        # every N steps, for breakage:
        res = model.compute(ids, ..., want_details=True); res.patches(id); res.node_forces(id)
    """

    _F64_0x3 = np.zeros((0, 3))

    def __init__(self, params=None, *, leaf_size=24, temporal_culling=True):
        if params is None:
            params = ContactParams()
        if not isinstance(params, ContactParams):
            raise TypeError(f"params must be a ContactParams, got {type(params).__name__}")
        self._params = params
        #: skip nodes that cannot have reached the other body since they were last found
        #: outside it (exact: a bound on their motion from the states); off only to test it
        self.temporal_culling = bool(temporal_culling)
        #: from this many candidate pairs on, a step runs on all of numba's threads
        #: (``numba.set_num_threads``); below, one thread (measured: 125 grains, 661 pairs,
        #: are a little slower on two threads; 1,000 grains, 5,328 pairs, 1.8× faster).
        #: The results are the same either way.
        self.parallel_pairs = PARALLEL_PAIRS
        self.leaf_size = int(leaf_size)
        if self.leaf_size < 1:
            raise ValueError(f"leaf_size must be >= 1, got {leaf_size!r}")
        self._geoms = {}  # id -> _Geometry, insertion order = row order
        self._walls = {}  # id -> normal
        self._hist = {}  # pair key -> (hist (n, 6), stamp (n,)) kept across repacks
        self._areas = {}  # id(particle) -> (particle, node areas): computed once per particle
        self._frag_pose = {}  # fragment id -> (pos, rot) it had as part of its parent at the last step
        self._pending = None  # row order of the live pair table when bodies were replaced (incremental update)
        #: update the pair list around replaced or removed bodies instead of rebuilding it
        #: (the same contacts either way; off only to test it)
        self.incremental_updates = True
        #: pair-list updates around replaced bodies (instead of a rebuild)
        self.n_updates = 0
        self._step = 0
        self._dirty = True
        self._pairs_valid = False
        self._ids = np.zeros(0, dtype=np.int64)
        self._wall_ids = np.zeros(0, dtype=np.int64)
        self._ids.flags.writeable = False
        self._wall_ids.flags.writeable = False
        self.n_rebuilds = 0
        self._watch_code = CRIT_NONE  # the criterion watch (watch()): code, {id: strength}, the bflt it is in
        self._watch_strengths = {}
        self._watch_bflt = None

    @property
    def params(self):
        """The :class:`ContactParams` (fixed for the model's life)."""
        return self._params

    # ------------------------------------------------------------------ bodies and walls
    def add_body(self, id, particle):
        """Register body ``id`` (int, unique among bodies and walls) with its :class:`ImageParticle`."""
        id = int(id)
        if id in self._geoms or id in self._walls:
            raise ValueError(f"id {id} is already registered")
        if not isinstance(particle, ImageParticle):
            raise TypeError(f"particle must be an ImageParticle, got {type(particle).__name__}")
        self._geoms[id] = self._geometry(particle)
        self._structure_changed()

    def _geometry(self, particle):
        hit = self._areas.get(id(particle))
        if hit is None or hit[0] is not particle:
            hit = (particle, node_areas(particle))
            self._areas[id(particle)] = hit
        return _Geometry(particle, self.leaf_size, hit[1])

    def _forget_areas(self):
        used = {id(g.particle) for g in self._geoms.values()}
        self._areas = {k: v for k, v in self._areas.items() if k in used}

    def remove_body(self, id):
        """Forget body ``id`` and every tangential history it takes part in."""
        id = int(id)
        if id not in self._geoms:
            raise KeyError(f"no body with id {id}")
        if self._dirty or not self._pairs_valid or not self.incremental_updates:
            self._save_history()
        del self._geoms[id]
        self._hist = {k: v for k, v in self._hist.items() if id not in (k[1], k[2])}
        self._frag_pose.pop(id, None)
        self._forget_areas()
        self._structure_changed(incremental=True)

    def add_wall(self, id, normal):
        """Register plane wall ``id`` with its unit ``normal`` towards the grains (fixed)."""
        id = int(id)
        if id in self._geoms or id in self._walls:
            raise ValueError(f"id {id} is already registered")
        n = np.asarray(normal, dtype=np.float64).reshape(-1)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0.0:
            raise ValueError(f"wall normal must be a finite non-zero 3-vector, got {normal!r}")
        self._walls[id] = n / np.linalg.norm(n)
        self._structure_changed()

    def remove_wall(self, id):
        id = int(id)
        if id not in self._walls:
            raise KeyError(f"no wall with id {id}")
        self._save_history()
        del self._walls[id]
        self._hist = {k: v for k, v in self._hist.items() if not (k[0] == 1 and k[2] == id)}
        self._structure_changed()

    def particle(self, id):
        """The :class:`ImageParticle` of body ``id``."""
        return self._geoms[int(id)].particle

    def _structure_changed(self, *, incremental=False):
        """Bodies or walls changed: the packed arrays and the pair list follow at the next step.

        ``incremental`` (bodies removed or replaced, the live list valid): the list is
        updated around the changed bodies (:meth:`_apply_pending`); otherwise rebuilt.
        """
        if incremental and self.incremental_updates and not self._dirty and self._pairs_valid:
            if self._pending is None:
                self._pending = self._ids  # the row order the live pair table refers to
        else:
            self._save_history()
            self._dirty = True
            self._pairs_valid = False
            self._pending = None
        self._ids = np.fromiter(self._geoms.keys(), dtype=np.int64, count=len(self._geoms))
        self._wall_ids = np.fromiter(self._walls.keys(), dtype=np.int64, count=len(self._walls))
        self._ids.flags.writeable = False
        self._wall_ids.flags.writeable = False

    @property
    def ids(self):
        """(B,) int64 body ids in row order (read-only; the same object until a body is added or removed)."""
        return self._ids

    @property
    def wall_ids(self):
        """(W,) int64 wall ids in row order (read-only)."""
        return self._wall_ids

    @property
    def n_nodes(self):
        """Total number of surface nodes of the registered bodies."""
        return int(sum(g.nodes.shape[0] for g in self._geoms.values()))

    # ------------------------------------------------------------------ checkpoints
    #: Attributes that :meth:`set_state` does not restore: the configuration, the
    #: registered shapes and everything :meth:`_repack` derives from them (packed
    #: geometry, parameters, per-step output buffers). Every other attribute of the
    #: model is state carried from step to step and is saved by :meth:`get_state`.
    _NOT_STATE = frozenset({
        "_params", "leaf_size", "_geoms", "_walls", "_ids", "_wall_ids", "_bint", "_bflt", "_axes", "_nodes",
        "_cl", "_cl_node", "_pool", "_wall_normal", "_radius", "_rot", "_force", "_torque", "_wall_force",
        "_ipar", "_info", "_fpar", "_skin", "_areas", "_store", "_place", "_pending", "_caps",
        "_watch_code", "_watch_strengths", "_watch_bflt",
    })
    #: Per-step scratch buffers: only their sizes are state (the kernel writes into them).
    _SCRATCH = {"_rec_int": np.int64, "_rec_flt": np.float64, "_pout": np.float64}

    def get_state(self):
        """The model's state between two steps, as plain values and arrays (copies), for a checkpoint.

        Generic over the model's attributes: everything but :attr:`_NOT_STATE` — the
        tangential histories (per pair and node, live and saved), the candidate-pair
        list, the temporal-culling bounds, the Verlet reference states, the step
        counter — plus the body and wall ids in row order. :meth:`set_state` on a model
        holding the same bodies and walls (same ids, same order, same particles)
        continues bit for bit.
        """
        import copy

        out = {k: copy.deepcopy(v) for k, v in vars(self).items() if k not in self._NOT_STATE and k not in self._SCRATCH}
        out["scratch_shapes"] = {k: list(getattr(self, k).shape) for k in self._SCRATCH if hasattr(self, k)}
        out["ids"] = np.array(self._ids)
        out["wall_ids"] = np.array(self._wall_ids)
        return out

    def set_state(self, state):
        """Restore :meth:`get_state`'s state; the same bodies and walls must be registered, in the same order."""
        import copy

        state = dict(state)
        ids, wall_ids = np.asarray(state.pop("ids")), np.asarray(state.pop("wall_ids"))
        scratch = state.pop("scratch_shapes", {})
        if not (np.array_equal(ids, self._ids) and np.array_equal(wall_ids, self._wall_ids)):
            raise ValueError(
                f"the contact state is for bodies {ids.tolist()} and walls {wall_ids.tolist()}; this model holds "
                f"bodies {self._ids.tolist()} and walls {self._wall_ids.tolist()}"
            )
        if not state.get("_dirty", True) and self._dirty:
            self._repack()  # the packed geometry the live state refers to
        for k in [k for k in vars(self) if k not in self._NOT_STATE and k not in self._SCRATCH and k not in state]:
            delattr(self, k)
        for k, v in state.items():
            setattr(self, k, copy.deepcopy(v))
        for k, shape in scratch.items():
            setattr(self, k, np.zeros(tuple(shape), dtype=self._SCRATCH[k]))

    def reset_history(self):
        """Set every tangential spring to zero."""
        self._hist = {}
        if not self._dirty and self._pairs_valid:
            self._stamp[:] = _NO_STAMP
            self._histbuf[:] = 0.0


    def update_pairs(self, pos, quat, wall_pos=None):
        """Bring the pair list up to date now after :meth:`replace_body`/:meth:`remove_body`, not at the next step.

        The incremental update the next :meth:`compute` would make (the changed bodies'
        pairs searched around them, the others' rows kept) is made here from the state
        given (rows in :attr:`ids` order, walls in :attr:`wall_ids` order), which must be
        the state of that next step — a host calls this at a breakage, between two steps,
        so that the step after it costs a normal step (plus the fragments' first full
        queries). The bodies' last poses are kept, so a further :meth:`replace_body`
        before the next step inherits histories as if none had been applied. Without a
        pending incremental change (a full rebuild is due, or nothing changed) it does
        nothing. Returns True if the list was updated.
        """
        if self._pending is None or self._dirty or not self._pairs_valid:
            return False
        nb, nw = self._ids.size, self._wall_ids.size
        pos = _as_rows(pos, (nb, 3), "pos")
        quat = _as_rows(quat, (nb, 4), "quat")
        wall_pos = self._F64_0x3 if wall_pos is None and nw == 0 else _as_rows(wall_pos, (nw, 3), "wall_pos")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat)) and np.all(np.isfinite(wall_pos))):
            return False  # left to the next step, which reports the bad state
        self._apply_pending(pos, quat, wall_pos)
        return True


    # ------------------------------------------------------------------ per step
    def _rows(self, ids):
        """Slot of each row of ``ids`` (None when ``ids`` is the model's own order)."""
        if ids is self._ids:
            return None
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if ids.shape == self._ids.shape and np.array_equal(ids, self._ids):
            return None
        if ids.size != self._ids.size or np.unique(ids).size != ids.size:
            raise ValueError(f"ids must list each of the {self._ids.size} registered bodies once, got {ids.size} ids")
        order = np.argsort(self._ids)
        where = np.searchsorted(self._ids, ids, sorter=order)
        where = np.minimum(where, self._ids.size - 1)
        slots = order[where]
        bad = self._ids[slots] != ids
        if np.any(bad):
            raise ValueError(f"unknown body id {int(ids[np.argmax(bad)])}")
        return slots

    def _run_kernel(self, pos, quat, vel, angvel, wall_pos, wall_vel, dt, update, want_rec, launch=None):
        """The contact step on the packed arrays (the kernel's buffers hold the results).

        ``launch(kernel, args)``, if given, makes the first kernel call instead of a plain
        ``kernel(*args)`` (the YADE host runs it on another thread while it writes to
        YADE); it must return once the call is done and raise what the call raised.
        """
        if self._dirty:
            self._repack()
        elif self._pending is not None:
            self._apply_pending(pos, quat, wall_pos)
        if self._watch_code != CRIT_NONE and self._watch_bflt is not self._bflt:
            self._fill_watch()
        fpar = self._fpar
        fpar[4] = dt
        ipar = self._ipar
        ipar[0] = self._step + 1 if update else self._step
        ipar[1] = update
        ipar[2] = want_rec or self._watch_code != CRIT_NONE  # a watched step keeps its records (last_result)
        ipar[4] = self.temporal_culling
        ipar[5] = self._watch_code
        for attempt in range(2):
            if not self._pairs_valid:
                # state is checked by the kernel first; rebuild only from finite state
                if np.all(np.isfinite(pos)) and np.all(np.isfinite(wall_pos)):
                    self._rebuild(pos, quat, wall_pos)
                else:
                    self._pairs_valid = False
            ipar[3] = self._pairs_valid
            # both kernels give identical results; threads only pay off with many pairs
            kernel = (_contact_kernel_parallel if self._pairs.shape[0] >= self.parallel_pairs
                      and numba.get_num_threads() > 1 else _contact_kernel)
            args = (self._bint, self._bflt, self._axes, self._nodes, self._cl, self._cl_node,
                    self._pool, self._wall_normal, self._pairs, self._histbuf, self._stamp, pos, quat, vel,
                    angvel, wall_pos, wall_vel, self._ref_pos if self._pairs_valid else pos,
                    self._ref_quat if self._pairs_valid else quat,
                    self._ref_wall if self._pairs_valid else wall_pos, fpar, ipar,
                    self._rot, self._force, self._torque, self._wall_force, self._bout,
                    self._rec_int, self._rec_flt, self._info, self._travel, self._recheck, self._pout,
                    self._recheck_cl)
            if launch is not None and attempt == 0:
                launch(kernel, args)
            else:
                kernel(*args)
            status = self._info[0]
            if status == _REBUILD:
                self._save_history()
                self._pairs_valid = False
                continue
            break
        if status == _BAD_BODY:
            s = int(self._info[1])
            raise ValueError(
                f"body {int(self._ids[s])}: non-finite or zero state (pos {pos[s].tolist()}, quat {quat[s].tolist()}, "
                f"vel {vel[s].tolist()}, angvel {angvel[s].tolist()})"
            )
        if status == _BAD_WALL:
            w = int(self._info[1])
            raise ValueError(f"wall {int(self._wall_ids[w])}: non-finite position {wall_pos[w].tolist()} or velocity {wall_vel[w].tolist()}")
        if not self._pairs_valid:
            raise ValueError("non-finite positions")  # pragma: no cover (caught by the kernel)
        if update:
            self._step += 1
            self._last_ids = self._ids
            self._frag_pose = {}

    def compute(self, ids, pos, quat, vel, angvel, wall_pos, wall_vel, dt, *, want_details=False):
        """Contact forces of one step (one numba call in the common case).

        Parameters
        ----------
        ids : (B,) int
            Body ids of the rows; fastest when it is :attr:`ids` itself.
        pos : (B, 3) float
            Centroid positions, world, m.
        quat : (B, 4) float
            Orientations (w, x, y, z), body → world, unit.
        vel : (B, 3) float
            Centroid velocities, m/s (YADE: the mid-step velocity).
        angvel : (B, 3) float
            Angular velocities, world frame, rad/s.
        wall_pos : (W, 3) float or None
            A point of each wall's plane, rows in :attr:`wall_ids` order, m.
        wall_vel : (W, 3) float or None
            Wall velocities, m/s.
        dt : float
            Time step, s (for the incremental tangential spring).
        want_details : bool, keyword-only
            Also keep the node records behind :meth:`ContactResult.node_forces` and
            :meth:`ContactResult.patches` (costs a copy; breakage checks ask for it).

        Returns
        -------
        ContactResult

        Raises
        ------
        ValueError
            Wrong shapes, unknown ids, non-finite state (naming the body), dt <= 0.
        """
        if not dt > 0.0 or not math.isfinite(dt):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        nb = self._ids.size
        nw = self._wall_ids.size
        slots = self._rows(ids)
        pos = _as_rows(pos, (nb, 3), "pos")
        quat = _as_rows(quat, (nb, 4), "quat")
        vel = _as_rows(vel, (nb, 3), "vel")
        angvel = _as_rows(angvel, (nb, 3), "angvel")
        if nw == 0 and wall_pos is None:
            wall_pos = wall_vel = self._F64_0x3
        else:
            wall_pos = _as_rows(wall_pos, (nw, 3), "wall_pos")
            wall_vel = _as_rows(wall_vel, (nw, 3), "wall_vel") if wall_vel is not None else np.zeros((nw, 3))
        if slots is not None:
            inv = np.empty_like(slots)
            inv[slots] = np.arange(slots.size)
            pos, quat, vel, angvel = pos[inv], quat[inv], vel[inv], angvel[inv]
        self._run_kernel(pos, quat, vel, angvel, wall_pos, wall_vel, float(dt), True, bool(want_details))
        force = self._force.copy()
        torque = self._torque.copy()
        if slots is not None:
            force = force[slots]
            torque = torque[slots]
        info = self._info.tolist()
        records = None
        if want_details:
            k = info[4]
            records = (self._rec_int[:k].copy(), self._rec_flt[:k].copy(), self._ids, self._wall_ids)
        return ContactResult(
            np.asarray(ids, dtype=np.int64) if slots is not None else self._ids,
            force,
            torque,
            self._wall_ids,
            self._wall_force.copy(),
            info[2],
            info[3],
            self._pairs.shape[0],
            self._fpar.item(F_MAX_OVERLAP),
            bool(want_details),
            records,
            elastic_energy=self._fpar.item(F_ELASTIC),
            friction_dissipation=self._fpar.item(F_DISSIPATION),
            dt_critical=self._fpar.item(F_DT_CRIT),
        )

    def compute_forces(self, pos, quat, vel, angvel, wall_pos, wall_vel, dt):
        """Per-step fast path of :meth:`compute`: no reordering, no result object.

        Rows must follow :attr:`ids` (walls :attr:`wall_ids`) and the arrays must be
        float64, C-contiguous, of the shapes of :meth:`compute` (``wall_pos``/``wall_vel``
        may be None without walls). Non-finite states raise ``ValueError`` as in
        :meth:`compute`; the tangential histories advance the same way.

        Returns
        -------
        force, torque : (B, 3) float
        wall_force : (W, 3) float
            The model's own buffers, valid until the next call (copy them to keep them).
            :meth:`last_result` wraps them in a :class:`ContactResult` when needed.
        """
        nb = self._ids.size
        nw = self._wall_ids.size
        if wall_pos is None and nw == 0:
            wall_pos = wall_vel = self._F64_0x3
        for name, a, shape in (("pos", pos, (nb, 3)), ("quat", quat, (nb, 4)), ("vel", vel, (nb, 3)),
                               ("angvel", angvel, (nb, 3)), ("wall_pos", wall_pos, (nw, 3)),
                               ("wall_vel", wall_vel, (nw, 3))):
            if type(a) is not np.ndarray or a.shape != shape or a.dtype is not _F64 or not a.flags.c_contiguous:
                raise ValueError(f"{name} must be a C-contiguous float64 array of shape {shape}, got "
                                 f"{type(a).__name__} {getattr(a, 'shape', '')} {getattr(a, 'dtype', '')}")
        if not dt > 0.0 or not math.isfinite(dt):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        self._run_kernel(pos, quat, vel, angvel, wall_pos, wall_vel, float(dt), True, False)
        return self._force, self._torque, self._wall_force

    def wall_stiffness(self):
        """(W,) float: each wall's contact stiffness at the last step, N/m (rows follow :attr:`wall_ids`).

        The sum of ``max(kn, ks)`` of the node springs on the wall, as the per-body sums of
        the time-step rule; a servo-controlled wall needs it
        (:mod:`idem_yade.mechanics.servo`). Zero before the first step.
        """
        if self._dirty:
            return np.zeros(self._wall_ids.size)
        return self._fpar[N_FPAR:N_FPAR + self._wall_ids.size].copy()

    def last_result(self, *, details=False):
        """:class:`ContactResult` of the last :meth:`compute` or :meth:`compute_forces`.

        Rows follow :attr:`ids`; call it before the next step. ``details``: with the node
        records, which a step keeps when it asked for them or when a criterion is watched
        (:meth:`watch`); RuntimeError otherwise.
        """
        info = self._info.tolist()
        f = self._fpar
        records = None
        if details:
            if self._dirty or not self._ipar[2]:
                raise RuntimeError("the last contact step kept no node records: compute(want_details=True) or "
                                   "watch() a criterion")
            k = info[4]
            records = (self._rec_int[:k].copy(), self._rec_flt[:k].copy(), self._ids, self._wall_ids)
        return ContactResult(self._ids, self._force.copy(), self._torque.copy(), self._wall_ids,
                             self._wall_force.copy(), info[2], info[3], self._pairs.shape[0], f.item(F_MAX_OVERLAP),
                             bool(details), records, elastic_energy=f.item(F_ELASTIC),
                             friction_dissipation=f.item(F_DISSIPATION), dt_critical=f.item(F_DT_CRIT))

    # ------------------------------------------------------------------ the criterion watch
    #: Criterion names (:data:`idem_yade.breakage.stress.CRITERIA`) → the ratio the watch computes.
    _CRITERION_CODES = {"both": CRIT_TRESCA, "tresca": CRIT_TRESCA, "von_mises": CRIT_VON_MISES,
                        "either": CRIT_VON_MISES}

    def watch(self, strengths, criterion="both"):
        """Evaluate the breakage criterion of the bodies ``strengths`` names at every step, in the kernel.

        Each step then also gives the largest criterion ratio over them (:meth:`watched`):
        the stress of Eq. 10 from the same node forces the step applies, about each
        body's centroid at that step, over its particle's volume; ``σ_T / σ_B`` (Eq. 11)
        for ``"both"`` and ``"tresca"`` (``"both"`` is the Tresca condition,
        :func:`~idem_yade.breakage.stress.criterion_met`), ``σ_v / σ_B`` (Eq. 12) for
        ``"von_mises"`` and ``"either"``; and each watched step keeps its node records, so
        that :meth:`last_result` ``(details=True)`` can give a breakage check the step at
        which the ratio passed 1. The forces are not changed.

        Parameters
        ----------
        strengths : dict or None
            ``{body id: σ_B (Pa, > 0; inf: not watched)}``; ids not registered are
            ignored (they are watched once added). None or empty: stop watching. Kept by
            reference: pass a new dict to change it.
        criterion : {"both", "tresca", "von_mises", "either"}
        """
        code = self._CRITERION_CODES.get(criterion)
        if code is None:
            raise ValueError(f"criterion must be one of {tuple(self._CRITERION_CODES)}, got {criterion!r}")
        if not strengths:
            self._watch_code, self._watch_strengths, self._watch_bflt = CRIT_NONE, {}, None
            return
        if strengths is self._watch_strengths and code == self._watch_code:
            return
        for i, v in strengths.items():
            if not (float(v) > 0.0):  # (NaN fails too)
                raise ValueError(f"strength of body {i} must be > 0 Pa (inf: not watched), got {v!r}")
        self._watch_code, self._watch_strengths, self._watch_bflt = code, strengths, None

    def _fill_watch(self):
        get = self._watch_strengths.get
        self._bflt[:, B_STRENGTH] = [float(get(int(i), math.inf)) for i in self._ids.tolist()]
        self._watch_bflt = self._bflt

    def watched(self):
        """``(ratio, body id)``: the largest criterion ratio of the watched bodies at the last step and whose it is.

        Exact (to round-off, the ratio :func:`~idem_yade.breakage.breaker.check_criterion`
        computes from the node forces) where it may reach 1; below about 0.58 (Tresca), a
        bound under the ratio. ``(0.0, None)`` without a watch or before a step.
        """
        if self._watch_code == CRIT_NONE or self._dirty:
            return 0.0, None
        row = int(self._info[5])
        if row < 0:
            return 0.0, None
        return float(self._fpar[F_RATIO]), int(self._ids[row])

    def stress_moments(self):
        """(B, 6) first moment of each body's node forces at the last step, ``sym Σ f ⊗ (p − x)`` (N·m).

        Columns xx, yy, zz, xy, xz, yz; rows in :attr:`ids` order, ``x`` the centroid at
        that step; divided by the volume it is the stress of Eq. 10. The kernel sums them
        only while a criterion watch is on (:meth:`watch`): zeros without one.
        """
        if self._dirty:
            return np.zeros((self._ids.size, 6))
        return self._bout[:, B_MOMENT:B_MOMENT + 6].copy()

    def criterion_ratios(self, strengths, criterion="both"):
        """(B,) each body's criterion ratio at the last step, exact (rows in :attr:`ids` order).

        ``strengths``: (B,) σ_B in Pa, or one value for all; ``criterion`` as :meth:`watch`.
        """
        code = self._CRITERION_CODES.get(criterion)
        if code is None:
            raise ValueError(f"criterion must be one of {tuple(self._CRITERION_CODES)}, got {criterion!r}")
        s = np.broadcast_to(np.asarray(strengths, dtype=np.float64), (self._ids.size,)).copy()
        if np.any(~(s > 0.0)):
            raise ValueError(f"strengths must be > 0 Pa, got {s[~(s > 0.0)][0]!r}")
        vol = np.array([self._geoms[int(i)].particle.volume for i in self._ids.tolist()], dtype=np.float64)
        return criterion_ratios(np.ascontiguousarray(self.stress_moments()), vol, s, code)

    def overlaps(self, ids, pos, quat, wall_pos=None, *, tolerance=0.0):
        """Overlaps deeper than ``tolerance`` (m), without touching the histories.

        Returns a list of :class:`Overlap` (one per overlapping pair, with its deepest
        node overlap and its number of penetrating nodes), deepest first. Used to
        report initial overlaps before a run.
        """
        nb = self._ids.size
        nw = self._wall_ids.size
        slots = self._rows(ids)
        pos = _as_rows(pos, (nb, 3), "pos")
        quat = _as_rows(quat, (nb, 4), "quat")
        if nw == 0 and wall_pos is None:
            wall_pos = self._F64_0x3
        else:
            wall_pos = _as_rows(wall_pos, (nw, 3), "wall_pos")
        if slots is not None:
            inv = np.empty_like(slots)
            inv[slots] = np.arange(slots.size)
            pos, quat = pos[inv], quat[inv]
        zeros = np.zeros((nb, 3))
        self._run_kernel(pos, quat, zeros, zeros, wall_pos, np.zeros_like(wall_pos), 1.0, False, True)
        k = int(self._info[4])
        rec_int = self._rec_int[:k]
        depth = self._rec_flt[:k, 9]
        found = {}
        for (owner, other, kind), d in zip(rec_int.tolist(), depth.tolist()):
            if kind == 0:
                a, b = sorted((int(self._ids[owner]), int(self._ids[other])))
            else:
                a, b = int(self._ids[owner]), int(self._wall_ids[other])
            key = (a, b, kind == 1)
            dmax, n = found.get(key, (0.0, 0))
            found[key] = (max(dmax, d), n + 1)
        out = [Overlap(a, b, w, d, n) for (a, b, w), (d, n) in found.items() if d > tolerance]
        out.sort(key=lambda o: -o.depth)
        return out

    @property
    def dt_critical(self):
        """Critical time step of the bodies in contact at the last step, s (``inf`` without contact).

        ``min_b sqrt(m_b* / k_b)``: ``k_b`` the summed stiffness ``Σ max(k_n, k_s)`` of the
        node springs acting on body ``b`` at that step, ``m_b*`` its
        :func:`effective_mass`.
        """
        return float(self._fpar[F_DT_CRIT]) if not self._dirty else math.inf

    def body_stiffness(self):
        """(B,) summed node stiffness ``k_b`` of each body at the last step, N/m (rows in :attr:`ids` order)."""
        if self._dirty:
            return np.zeros(self._ids.size)
        return self._bout[:, 0].copy()

    def node_weights(self, id):
        """(N,) stiffness weight of each node of body ``id`` (order of ``particle.nodes``).

        ``a_p / reference_area`` with ``stiffness="per_area"``, 1 with ``"per_node"``;
        a node's stiffness against a wall is ``kn`` times its weight, half of that in a
        grain–grain pair.
        """
        g = self._geoms[int(id)]
        w = np.empty(g.area.size)
        if self.params.stiffness == "per_area":
            w[g.perm] = g.area / self.params.reference_area
        else:
            w[:] = 1.0
        return w

    def critical_timestep(self):
        """Bound on the critical step of the registered bodies, s: every node of each body in contact.

        ``min_b sqrt(m_b* / (max(kn, ks) Σ_p w_p))`` over the bodies, ``w_p`` their node
        weights (:meth:`node_weights`): no overlap of a body with walls can engage more
        stiffness than all its nodes. A fixed time step is checked against it before a
        run (:mod:`idem_yade.mechanics.timestep`); ``inf`` without bodies.
        """
        k = max(self.params.kn, self.params.ks)
        per_area = self.params.stiffness == "per_area"
        cache = self.__dict__.setdefault("_dt_of", {})  # particle id -> (particle, its bound)
        dt = math.inf
        for g in self._geoms.values():
            hit = cache.get(id(g.particle))
            if hit is None or hit[0] is not g.particle:
                w = float(g.area.sum()) / self.params.reference_area if per_area else float(g.area.size)
                hit = cache[id(g.particle)] = (g.particle, math.sqrt(g.m_eff / (k * w)))
            dt = min(dt, hit[1])
        if len(cache) > 2 * len(self._geoms) + 64:  # forget the particles of removed bodies
            live = {id(g.particle) for g in self._geoms.values()}
            self.__dict__["_dt_of"] = {i: v for i, v in cache.items() if i in live}
        return dt

    # ------------------------------------------------------------------ breakage
    def replace_body(self, parent_id, fragments):
        """Replace body ``parent_id`` by its fragments, carrying the tangential histories over.

        Parameters
        ----------
        parent_id : int
            A registered body.
        fragments : sequence of (int, ImageParticle)
            New ids and particles. Each particle must share the parent's grid frame (as
            :func:`idem_yade.breakage.fragment.make_fragments` makes them: same voxel
            size, ``origin`` in the parent's grid) and be placed in the world by the
            parent's pose.

        Notes
        -----
        A fragment keeps the parent's surface nodes that lie on its surface
        (:meth:`ImageParticle.from_mask <idem_yade.particles.particle.ImageParticle.from_mask>`
        with ``parent``); those nodes are recognised by their position in the shared grid
        frame, and keep their spring histories against walls and other grains. The
        histories of a neighbour's nodes that touched the parent go to the fragment in
        whose field the node lies deepest (at the positions of the last step). Histories
        of the new nodes (fracture faces) start from zero.
        """
        parent_id = int(parent_id)
        if parent_id not in self._geoms:
            raise KeyError(f"no body with id {parent_id}")
        frags = [(int(i), p) for i, p in fragments]
        for i, p in frags:
            if i in self._geoms or i in self._walls:
                raise ValueError(f"id {i} is already registered")
            if not isinstance(p, ImageParticle):
                raise TypeError(f"fragment {i}: particle must be an ImageParticle, got {type(p).__name__}")
        parent = self._geoms[parent_id]
        geoms = {i: self._geometry(p) for i, p in frags}
        # incremental (the live list stays): only the parent's springs are needed here
        inc = self.incremental_updates and not self._dirty and self._pairs_valid
        self._save_history(involving=parent_id if inc else None)
        new_hist = _inherit_histories(parent_id, parent, geoms, self._hist, self._geoms, self._walls,
                                      self._pose, self._step)
        pose = self._pose(parent_id)
        self._hist = {k: v for k, v in self._hist.items() if parent_id not in (k[1], k[2])}
        self._hist.update(new_hist)
        del self._geoms[parent_id]
        self._frag_pose.pop(parent_id, None)
        for i, g in geoms.items():
            self._geoms[i] = g
            if pose is not None:
                self._frag_pose[i] = _fragment_pose(pose, parent.particle, g.particle)
        self._forget_areas()
        self._structure_changed(incremental=True)

    def _pose(self, id):
        """``(pos (3,), rot (3, 3))`` of body ``id`` at the last updating step, or None."""
        if id in self._frag_pose:
            return self._frag_pose[id]
        if not hasattr(self, "_bout"):
            return None
        hit = np.flatnonzero(self._last_ids == id)
        if hit.size == 0:
            return None
        s = int(hit[0])
        if s >= self._bout.shape[0] or not np.all(np.isfinite(self._bout[s])):
            return None
        return self._bout[s, 1:4].copy(), self._bout[s, 4:13].reshape(3, 3).copy()
