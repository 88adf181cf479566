"""The bookkeeping of contacts behind :class:`~idem_yade.mechanics.contact.ContactModel`: geometry, packing, pair lists, inherited histories.

Contract: private to :mod:`idem_yade.mechanics.contact`. :class:`_Geometry` prepares a
body's nodes, clusters and field once; :class:`_PairLists` (a base of ``ContactModel``)
packs the bodies into the kernel's arrays and keeps the candidate pairs and their
history slabs (Verlet rebuilds, incremental updates after a replacement);
:func:`_inherit_histories` gives a fragment its parent's and neighbours' tangential
histories. Nothing here changes the law or the results: only where the data live.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy.spatial import cKDTree

from ._contact_kernel import B_MOMENT, B_STRENGTH, B_VOLUME, N_BFLT, N_BOUT, _NO_STAMP, F_DT_CRIT, N_FPAR, POUT, _live_slabs
from ._contact_law import effective_mass, node_areas
from ..particles.field import redistance

log = logging.getLogger(__name__)


# per-body geometry prepared once
# =======================================================================================


class _Geometry:
    """A particle's nodes grouped in clusters, its field flattened and its constants."""

    __slots__ = ("particle", "nodes", "perm", "cl_center", "cl_radius", "cl_count", "field", "shape",
                 "goff", "inv_h", "lipschitz", "radius", "area", "m_eff")

    def __init__(self, particle, leaf, area=None):
        self.particle = particle
        nodes = np.asarray(particle.nodes, dtype=np.float64)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or nodes.shape[0] == 0:
            raise ValueError(f"particle has no surface nodes (shape {nodes.shape})")
        perm, counts = _kd_clusters(nodes, leaf)
        self.perm = perm
        self.nodes = np.ascontiguousarray(nodes[perm])
        self.area = np.ascontiguousarray((node_areas(particle) if area is None else area)[perm])
        self.m_eff = effective_mass(particle)
        starts = np.r_[0, np.cumsum(counts)[:-1]]
        centers = np.add.reduceat(self.nodes, starts, axis=0) / counts[:, None]
        d = np.linalg.norm(self.nodes - np.repeat(centers, counts, axis=0), axis=1)
        self.cl_center = centers
        self.cl_radius = np.maximum.reduceat(d, starts) * (1.0 + 1e-12) + 1e-15
        self.cl_count = counts
        h = float(particle.voxel_size)
        # the contacts read the re-distanced field (|∇D| ≈ 1 near the surface): its value is
        # the true overlap, and the force, the gradient of ½ k D², has magnitude k D |∇D|
        fld = np.ascontiguousarray(redistance(particle.field, h), dtype=np.float64)
        self.field = fld.ravel()
        self.shape = fld.shape
        self.inv_h = 1.0 / h
        self.goff = np.asarray(particle.centroid, dtype=np.float64) - np.asarray(particle.field_origin, dtype=np.float64)
        # Strategy: inside a cell the trilinear gradient's component a is a convex
        # combination of the cell's edge differences along a, so |∇D| <= sqrt(Σ_a M_a²)
        # with M_a the largest |difference| along a over the grid, divided by h.
        m = [float(np.abs(np.diff(fld, axis=a)).max()) for a in range(3)]
        self.lipschitz = math.sqrt(sum(x * x for x in m)) / h
        # the trilinear zero level may bulge a little beyond the marching-cubes vertices
        # between them: one voxel of margin keeps the sphere tests conservative
        self.radius = float(max(particle.bounding_radius, np.linalg.norm(nodes, axis=1).max())) + h


def _pair_key(kind, a, b):
    """One int64 for the pair key ``(kind, id a, id b)`` (ids below 2**31)."""
    return (int(kind) << 62) | (int(a) << 31) | int(b)


def _pair_keys(kind, a, b):
    """:func:`_pair_key` of arrays."""
    return (np.asarray(kind, np.int64) << 62) | (np.asarray(a, np.int64) << 31) | np.asarray(b, np.int64)


def _key_tuple(key):
    """The ``(kind, id a, id b)`` of an int key."""
    return (key >> 62, (key >> 31) & 0x7FFFFFFF, key & 0x7FFFFFFF)


def _kd_clusters(points, leaf):
    """Split points recursively at the median of their longest extent until <= leaf per group.

    Returns the permutation that lists the groups one after the other, and the group sizes.
    """
    groups = []
    stack = [np.arange(points.shape[0])]
    while stack:
        idx = stack.pop()
        if idx.size <= leaf:
            groups.append(idx)
            continue
        pts = points[idx]
        axis = int(np.argmax(pts.max(axis=0) - pts.min(axis=0)))
        order = np.argsort(pts[:, axis], kind="stable")
        half = idx.size // 2
        stack.append(idx[order[half:]])
        stack.append(idx[order[:half]])
    return np.concatenate(groups), np.array([g.size for g in groups], dtype=np.int64)


_F64 = np.dtype(np.float64)


def _as_rows(x, shape, name):
    """float64 C-contiguous array of exactly ``shape`` (fast path when it already is)."""
    if type(x) is np.ndarray and x.dtype is _F64 and x.shape == shape and x.flags.c_contiguous:
        return x
    a = np.ascontiguousarray(x, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return a


# =======================================================================================


class _PairLists:
    """Packing of the bodies into the kernel's arrays and the pair lists; a base of :class:`~idem_yade.mechanics.contact.ContactModel`."""

    # ------------------------------------------------------------------ packing
    def _store_geometry(self, g):
        """Append ``g``'s nodes, clusters and field to the persistent packed arrays; returns its offsets.

        Strategy (incremental updates): the big packed arrays (every body's nodes, clusters
        and field) only grow, by whole bodies appended at their end, with room to spare, so a
        breakage copies the fragments' data and not everyone's; a removed body leaves a hole
        that :meth:`_repack` squeezes out once holes are half the arrays. Bodies of one
        particle object (copies of one grain image) share one copy.
        """
        st = self._store
        nn = g.nodes.shape[0]
        nc = g.cl_count.size
        nf = g.field.size
        need = {"nodes": st["n_nodes"] + nn, "cl": st["n_cl"] + nc, "pool": st["n_pool"] + nf}
        for name, n in need.items():
            arr = st[name]
            if arr.shape[0] < n:
                grown = np.zeros((max(n, int(1.5 * arr.shape[0]) + 16),) + arr.shape[1:], dtype=arr.dtype)
                grown[: arr.shape[0]] = arr
                st[name] = grown
                if name == "cl":
                    nodes_of = np.zeros((grown.shape[0], 2), dtype=np.int64)
                    nodes_of[: st["cl_node"].shape[0]] = st["cl_node"]
                    st["cl_node"] = nodes_of
        n0, c0, f0 = st["n_nodes"], st["n_cl"], st["n_pool"]
        w = g.area / self.params.reference_area if self.params.stiffness == "per_area" else np.ones(nn)
        st["nodes"][n0:n0 + nn, :3] = g.nodes
        st["nodes"][n0:n0 + nn, 3] = w
        st["cl"][c0:c0 + nc, :3] = g.cl_center
        st["cl"][c0:c0 + nc, 3] = g.cl_radius
        ends = n0 + np.cumsum(g.cl_count)
        st["cl_node"][c0:c0 + nc, 0] = ends - g.cl_count
        st["cl_node"][c0:c0 + nc, 1] = ends
        st["pool"][f0:f0 + nf] = g.field
        st["n_nodes"], st["n_cl"], st["n_pool"] = n0 + nn, c0 + nc, f0 + nf
        place = (n0, nn, c0, nc, f0, nf)
        row = (*g.goff, g.inv_h, g.lipschitz, g.radius, g.m_eff)
        self._place[id(g.particle)] = (g.particle, place, row, np.asarray(g.particle.axes, dtype=np.float64))
        return place

    def _new_store(self):
        self._store = {"nodes": np.zeros((0, 4)), "cl": np.zeros((0, 4)), "cl_node": np.zeros((0, 2), dtype=np.int64),
                       "pool": np.zeros(1), "n_nodes": 0, "n_cl": 0, "n_pool": 0}
        self._place = {}

    def _repack(self):
        """Pack every body (:meth:`_pack_bodies`) and start a new pair list."""
        self._pack_bodies()
        self._reset_pairs()
        self._dirty = False
        self._pairs_valid = False
        self._pending = None

    def _pack_bodies(self, *, keep_skin=False):
        """The per-body packed arrays in row order, and the persistent node/cluster/field arrays.

        ``keep_skin``: keep the Verlet skin of the live pair list (or a smaller one), as an
        incremental update must.
        """
        geoms = list(self._geoms.values())
        nb = len(geoms)
        if not hasattr(self, "_store"):
            self._new_store()
        # squeeze the holes of removed bodies out once they are half the field pool
        live = {id(g.particle) for g in geoms}
        self._place = {k: v for k, v in self._place.items() if k in live}
        used = sum(v[1][5] for v in self._place.values())
        if self._store["n_pool"] > 2 * max(used, 1) + 1024:
            self._new_store()
        # Strategy: each particle's rows are made once, when it is stored; a repack stacks them
        bint, bflt, axes = [], [], []
        for g in geoms:
            hit = self._place.get(id(g.particle))
            if hit is None or hit[0] is not g.particle:
                self._store_geometry(g)
                hit = self._place[id(g.particle)]
            n0, nn, c0, nc, f0, nf = hit[1]
            bint.append((n0, n0 + nn, c0, c0 + nc, f0, *g.shape))
            bflt.append(hit[2])
            axes.append(hit[3])
        self._bint = np.array(bint, dtype=np.int64).reshape(nb, 8)
        self._bflt = np.empty((nb, N_BFLT))
        self._bflt[:, :7] = np.array(bflt, dtype=np.float64).reshape(nb, 7)
        self._bflt[:, B_VOLUME] = [g.particle.volume for g in geoms]
        self._bflt[:, B_STRENGTH] = math.inf  # not watched (ContactModel.watch fills it in)
        self._axes = np.array(axes, dtype=np.float64).reshape(nb, 3, 3)
        st = self._store
        # nodes: body-frame position and stiffness weight (one array: one kernel argument);
        # views of the persistent arrays (C-contiguous prefixes)
        self._nodes = st["nodes"][: st["n_nodes"]]
        self._cl = st["cl"][: st["n_cl"]]
        self._cl_node = st["cl_node"][: st["n_cl"]]
        self._pool = st["pool"][: max(st["n_pool"], 1)]
        nw = len(self._walls)
        self._wall_normal = np.ascontiguousarray(np.array(list(self._walls.values())).reshape(nw, 3))
        self._radius = self._bflt[:, 5].copy()
        self._rot = np.zeros((nb, 3, 3))
        # per body, out of the kernel: summed node stiffness; position and rotation of the
        # last updating step (for replace_body)
        self._bout = np.full((nb, N_BOUT), np.nan)
        self._bout[:, 0] = 0.0
        self._bout[:, B_MOMENT:] = 0.0
        self._last_ids = self._ids
        self._force = np.zeros((nb, 3))
        self._torque = np.zeros((nb, 3))
        self._wall_force = np.zeros((nw, 3))
        self._ipar = np.zeros(6, dtype=np.int64)
        self._info = np.zeros(6, dtype=np.int64)
        skin = self.params.skin
        if skin is None:
            skin = 0.1 * float(self._radius.min()) if nb else 1.0
        self._skin = min(skin, self._skin) if keep_skin else skin
        p = self.params
        # kn, ks, mu, mu_wall, dt (per call), half skin; out: max overlap, elastic energy,
        # slip work, critical step (_contact_kernel.F_*)
        self._fpar = np.zeros(N_FPAR + nw)  # then each wall's contact stiffness, out
        self._fpar[:6] = (p.kn, p.ks, p.mu, p.wall_friction, 0.0, 0.5 * self._skin)
        self._fpar[F_DT_CRIT] = math.inf

    def _reset_pairs(self):
        """An empty pair list (its buffers)."""
        self._pairs = np.zeros((0, 5), dtype=np.int64)
        self._keys = np.zeros(0, dtype=np.int64)
        self._recheck_cl = np.zeros(0)
        self._sizes = np.zeros(0, dtype=np.int64)
        self._histbuf = np.zeros((0, 6))
        self._stamp = np.zeros(0, dtype=np.int64)
        self._travel = np.zeros(0)
        self._recheck = np.zeros(0)
        self._pout = np.zeros((0, POUT))
        self._rec_int = np.zeros((0, 3), dtype=np.int64)
        self._rec_flt = np.zeros((0, 10))

    def _save_history(self, involving=None):
        """Move the live history slabs back into the per-pair dict (before a rebuild).

        ``involving`` (a body id): only that body's pairs (a replacement that updates the
        list incrementally: the other pairs' springs stay live in their slabs).
        """
        if self._dirty or not self._pairs_valid or self._pairs.shape[0] == 0:
            return
        # Strategy: which slabs hold a spring of this step, in one compiled pass; only those
        # are copied out, pair by pair
        keys = self._keys
        if involving is not None:
            a_id = (keys >> 31) & 0x7FFFFFFF
            b_id = keys & 0x7FFFFFFF
            rows = np.flatnonzero((a_id == involving) | ((self._pairs[:, 2] == 0) & (b_id == involving)))
            live = np.zeros(keys.size, dtype=bool)
            live[rows] = _live_slabs(self._stamp, self._pairs[rows, 3], self._sizes[rows], self._step)
            self._hist = {k: v for k, v in self._hist.items() if involving not in (k[1], k[2])}
        else:
            live = _live_slabs(self._stamp, self._pairs[:, 3], self._sizes, self._step)
            in_list = set(keys.tolist())
            # saved histories of listed pairs that are no longer in contact go
            self._hist = {k: v for k, v in self._hist.items() if _pair_key(*k) not in in_list}
        geoms = self._geoms
        for p in np.flatnonzero(live).tolist():
            key = _key_tuple(int(keys[p]))
            if key[1] not in geoms or (key[0] == 0 and key[2] not in geoms):
                continue  # a body removed since the list was made (two breakages at one check)
            off = int(self._pairs[p, 3])
            size = int(self._sizes[p])
            self._hist[key] = (self._histbuf[off : off + size].copy(), self._stamp[off : off + size].copy())

    def _rebuild(self, pos, quat, wall_pos):
        """New candidate-pair list (bounding spheres + margin + skin); histories carried over.

        The live slabs must have been saved (:meth:`_save_history`) before the old list
        was invalidated.
        """
        ids = self._ids
        nb = ids.size
        reach = self.params.margin + self._skin
        rad = self._radius
        ia = ib = np.zeros(0, dtype=np.int64)
        if nb > 1:
            if nb <= 64:
                ia, ib = np.triu_indices(nb, 1)
            else:
                cand = cKDTree(pos).query_pairs(2.0 * float(rad.max()) + reach, output_type="ndarray")
                ia, ib = (cand[:, 0], cand[:, 1]) if cand.size else (ia, ib)
            d = np.linalg.norm(pos[ia] - pos[ib], axis=1)
            keep = d <= rad[ia] + rad[ib] + reach
            ia, ib = ia[keep], ib[keep]
            # order each pair by id, so a pair's key and slab layout do not depend on rows
            swap = ids[ia] > ids[ib]
            ia, ib = np.where(swap, ib, ia), np.where(swap, ia, ib)
        nw = self._wall_ids.size
        ba = wa = np.zeros(0, dtype=np.int64)
        if nw and nb:
            height = np.einsum("bwk,wk->bw", pos[:, None, :] - wall_pos[None, :, :], self._wall_normal)
            ba, wa = np.nonzero(height <= rad[:, None] + reach)
        # Strategy: the whole table at once: rows (a, b, kind, slab offset), slab sizes, keys
        a = np.concatenate([ia, ba]).astype(np.int64)
        b = np.concatenate([ib, wa]).astype(np.int64)
        kind = np.concatenate([np.zeros(ia.size, np.int64), np.ones(ba.size, np.int64)])
        nodes_of = self._bint[:, 1] - self._bint[:, 0]
        sizes = nodes_of[a] + np.where(kind == 0, nodes_of[np.minimum(b, max(nb - 1, 0))] if nb else 0, 0)
        offs = np.concatenate([[0], np.cumsum(sizes)[:-1]]) if sizes.size else np.zeros(0, np.int64)
        off = int(sizes.sum())
        # cluster slabs (temporal culling of whole clusters; body pairs only)
        clusters_of = self._bint[:, 3] - self._bint[:, 2]
        csizes = np.where(kind == 0, clusters_of[a] + clusters_of[np.minimum(b, max(nb - 1, 0))] if nb else 0, 0)
        coffs = np.concatenate([[0], np.cumsum(csizes)[:-1]]) if csizes.size else np.zeros(0, np.int64)
        table = np.column_stack([a, b, kind, offs, coffs]).astype(np.int64).reshape(-1, 5)
        other = np.where(kind == 0, ids[np.minimum(b, max(nb - 1, 0))] if nb else 0,
                         self._wall_ids[np.minimum(b, max(nw - 1, 0))] if nw else 0)
        keys = _pair_keys(kind, ids[a] if nb else a, other)
        # the slab buffers with room for the pairs of later fragments (:meth:`_append`)
        caps = self.__dict__.setdefault("_caps", {})
        room = int(1.5 * off) + 1024
        caps["_histbuf"] = np.zeros((room, 6))  # (lazily zeroed pages)
        caps["_stamp"] = np.empty(room, dtype=np.int64)
        caps["_recheck"] = np.empty(room)
        hist = caps["_histbuf"][:off]
        stamp = caps["_stamp"][:off]
        stamp[:] = _NO_STAMP
        caps["_recheck"][:off] = -1.0
        if self._hist:
            row_of = dict(zip(keys.tolist(), range(keys.size)))
            for key, (h, st) in self._hist.items():
                p = row_of.get(_pair_key(*key))
                if p is not None and h.shape[0] == sizes[p]:
                    o = int(offs[p])
                    hist[o : o + h.shape[0]] = h
                    stamp[o : o + h.shape[0]] = st
        self._hist = {}  # histories of pairs that left the list were not in contact
        self._pairs = np.ascontiguousarray(table)
        self._keys = keys
        self._sizes = sizes.astype(np.int64)
        self._histbuf = hist
        self._stamp = stamp
        # temporal culling state: every node is queried on the first step of a new list
        self._travel = np.zeros(table.shape[0])
        self._recheck = caps["_recheck"][:off]
        ncl = int(csizes.sum())
        caps["_recheck_cl"] = np.empty(int(1.5 * ncl) + 256)
        self._recheck_cl = caps["_recheck_cl"][:ncl]
        self._recheck_cl[:] = -1.0
        self._pout = np.zeros((table.shape[0], POUT))  # the kernel's per-pair outputs
        self._ensure_records(off)
        self._ref_pos = pos.copy()
        self._ref_quat = quat.copy()
        self._ref_wall = wall_pos.copy()
        self._pairs_valid = True
        self.n_rebuilds += 1

    def _apply_pending(self, pos, quat, wall_pos):
        """Bring the pair list up to date after bodies were replaced or removed, without rebuilding it.

        Strategy (incremental updates, docs/design.md §8): the pairs of the bodies that stay
        keep their rows, slabs, histories and culling state (their slots are renumbered);
        the removed bodies' rows go (their slabs are left as holes until the next full
        rebuild); the new bodies' pairs are searched around them only, with twice the skin
        (the other bodies' Verlet references are older: they may move by up to a skin from
        the new ones' before a rebuild), and appended with the histories the new bodies
        inherited. ``pos``, ``quat`` (rows in :attr:`ids` order) and ``wall_pos`` are the
        state of this step.
        """
        old_ids = self._pending
        self._pending = None
        new_ids = self._ids
        nb = new_ids.size
        if nb == 0 or self._pairs.shape[0] == 0 and old_ids.size == 0:
            self._repack()
            return
        # old slot -> new slot (-1: removed)
        where = {int(i): k for k, i in enumerate(new_ids.tolist())}
        remap = np.array([where.get(int(i), -1) for i in old_ids.tolist()], dtype=np.int64)
        if old_ids.size == 0:
            remap = np.zeros(0, dtype=np.int64)
        table = self._pairs
        body = table[:, 2] == 0
        a_new = remap[table[:, 0]]
        b_new = np.where(body, remap[np.minimum(table[:, 1], max(old_ids.size - 1, 0))], table[:, 1])
        keep = (a_new >= 0) & (~body | (b_new >= 0))
        kept = np.column_stack([a_new, b_new, table[:, 2], table[:, 3], table[:, 4]])[keep]
        keys, sizes = self._keys[keep], self._sizes[keep]
        travel = self._travel[keep]
        ref_pos = np.zeros((nb, 3))
        ref_quat = np.zeros((nb, 4))
        alive = remap >= 0
        ref_pos[remap[alive]] = self._ref_pos[alive]
        ref_quat[remap[alive]] = self._ref_quat[alive]
        fresh = np.setdiff1d(np.arange(nb), remap[alive])
        ref_pos[fresh] = pos[fresh]
        ref_quat[fresh] = quat[fresh]
        old_skin = self._skin
        old_bout, old_last = self._bout, self._last_ids
        self._pack_bodies(keep_skin=True)
        # the kept bodies' poses of the last step (replace_body reads them) until the next step writes them
        row_of = {int(i): k for k, i in enumerate(old_last.tolist())}
        src = np.array([row_of.get(int(i), -1) for i in new_ids.tolist()], dtype=np.int64)
        have = (src >= 0) & (src < old_bout.shape[0])
        self._bout[have] = old_bout[src[have]]
        self._last_ids = new_ids
        reach = self.params.margin + old_skin + self._skin
        rad = self._radius
        ids = new_ids
        rows = []
        if fresh.size:
            # the new bodies' neighbours among all bodies (and among themselves, once)
            cand = cKDTree(pos).query_ball_point(pos[fresh], 2.0 * float(rad.max()) + reach)
            is_fresh = np.zeros(nb, dtype=bool)
            is_fresh[fresh] = True
            for f, near in zip(fresh.tolist(), cand):
                near = np.asarray(near, dtype=np.int64)
                near = near[(near != f) & (~is_fresh[near] | (near > f))]
                d = np.linalg.norm(pos[near] - pos[f], axis=1)
                near = near[d <= rad[near] + rad[f] + reach]
                lo = np.where(ids[near] < ids[f], near, f)
                hi = np.where(ids[near] < ids[f], f, near)
                rows.append(np.column_stack([lo, hi, np.zeros_like(lo)]))
            nw = self._wall_ids.size
            if nw:
                height = np.einsum("bwk,wk->bw", pos[fresh][:, None, :] - wall_pos[None, :, :], self._wall_normal)
                fa, wa = np.nonzero(height <= rad[fresh][:, None] + reach)
                rows.append(np.column_stack([fresh[fa], wa, np.ones_like(wa)]))
        add = np.concatenate(rows).astype(np.int64).reshape(-1, 3) if rows else np.zeros((0, 3), np.int64)
        nodes_of = self._bint[:, 1] - self._bint[:, 0]
        akind = add[:, 2]
        asizes = nodes_of[add[:, 0]] + np.where(akind == 0, nodes_of[np.minimum(add[:, 1], nb - 1)], 0)
        total = self._histbuf.shape[0]
        aoffs = total + np.concatenate([[0], np.cumsum(asizes)[:-1]]) if asizes.size else np.zeros(0, np.int64)
        nw = self._wall_ids.size
        aother = np.where(akind == 0, ids[np.minimum(add[:, 1], nb - 1)],
                          self._wall_ids[np.minimum(add[:, 1], max(nw - 1, 0))] if nw else 0)
        akeys = _pair_keys(akind, ids[add[:, 0]], aother)
        extra = int(asizes.sum())
        hist = np.zeros((extra, 6))
        stamp = np.full(extra, _NO_STAMP, dtype=np.int64)
        if self._hist and akeys.size:
            row_of = dict(zip(akeys.tolist(), range(akeys.size)))
            for key, (h, st) in self._hist.items():
                p = row_of.get(_pair_key(*key))
                if p is not None and h.shape[0] == asizes[p]:
                    o = int(aoffs[p]) - total
                    hist[o : o + h.shape[0]] = h
                    stamp[o : o + h.shape[0]] = st
        self._hist = {}  # the kept pairs' springs are live in their slabs; the new ones' are in place
        clusters_of = self._bint[:, 3] - self._bint[:, 2]
        acs = np.where(akind == 0, clusters_of[add[:, 0]] + clusters_of[np.minimum(add[:, 1], nb - 1)], 0)
        ctotal = self._recheck_cl.shape[0]
        acoffs = ctotal + np.concatenate([[0], np.cumsum(acs)[:-1]]) if acs.size else np.zeros(0, np.int64)
        self._append("_recheck_cl", np.full(int(acs.sum()), -1.0))
        self._pairs = np.ascontiguousarray(np.vstack([kept, np.column_stack([add, aoffs, acoffs])]).astype(np.int64))
        self._keys = np.concatenate([keys, akeys])
        self._sizes = np.concatenate([sizes, asizes]).astype(np.int64)
        self._append("_histbuf", hist)
        self._append("_stamp", stamp)
        self._append("_recheck", np.full(extra, -1.0))
        self._travel = np.concatenate([travel, np.zeros(add.shape[0])])
        self._pout = np.zeros((self._pairs.shape[0], POUT))
        self._ensure_records(self._histbuf.shape[0])
        # the new pairs' record rows (their slabs' offsets) touched now: the first step
        # with details would otherwise fault their fresh pages in (5-6 ms at 125 grains)
        self._rec_int[total:total + extra] = 0
        self._rec_flt[total:total + extra] = 0.0
        self._ref_pos = ref_pos
        self._ref_quat = ref_quat
        self.n_updates += 1

    def _ensure_records(self, n):
        """Room for ``n`` node records (one per slab row: the kernel writes a pair's at its slab offset).

        Strategy: the record buffers are scratch, written before they are read, so they are
        made uninitialised (a zeroed buffer of a thousand grains' slabs is tens of MB, whose
        clearing cost milliseconds), with a quarter to spare so that the few slabs a
        breakage appends seldom reallocate them.
        """
        if self._rec_int.shape[0] < n:
            room = n + n // 4 + 1024
            self._rec_int = np.empty((room, 3), dtype=np.int64)
            self._rec_flt = np.empty((room, 10))


    def _append(self, name, rows):
        """Append ``rows`` to the slab array ``name`` (a view of a buffer with room to spare).

        Strategy: the buffer doubles when full, so appending a few new pairs' slabs
        copies nothing most of the time (the slabs of a thousand grains' pairs are tens of MB).
        """
        caps = self.__dict__.setdefault("_caps", {})
        arr = getattr(self, name)
        n, k = arr.shape[0], rows.shape[0]
        cap = caps.get(name)
        if cap is None or arr.base is not cap or cap.shape[0] < n + k:
            cap = np.empty((max(n + k, 2 * n + 1024),) + arr.shape[1:], dtype=arr.dtype)
            cap[:n] = arr
            caps[name] = cap
        cap[n:n + k] = rows
        setattr(self, name, cap[:n + k])


def _fragment_pose(pose, parent, frag):
    """World pose of a fragment that sits where it was in its parent (shared grid frame)."""
    pos, rot = pose
    r = rot @ parent.axes.T
    return pos + r @ (frag.centroid - parent.centroid), r @ frag.axes


def _slab_layout(key, geoms):
    """``{body id: (offset, size)}`` of the halves of a pair's history slab (see ``_rebuild``)."""
    kind, a, b = key
    if kind == 1:
        return {a: (0, geoms[a].nodes.shape[0])}
    nb = geoms[b].nodes.shape[0]
    return {b: (0, nb), a: (nb, geoms[a].nodes.shape[0])}


def _inherit_histories(parent_id, parent, frags, hist, geoms, walls, pose_of, step):
    """Histories of the pairs of ``parent_id`` handed to its fragments (see ``ContactModel.replace_body``).

    Returns ``{new key: (hist (n, 6), stamp (n,))}``; only springs live at ``step`` move.
    """
    from ..particles.field import trilinear

    h = parent.particle.voxel_size
    p_grid = parent.particle.body_to_grid(parent.nodes)
    tree = cKDTree(p_grid)
    # parent slot of each fragment node (slab order), -1 for new nodes
    match = {}
    for i, g in frags.items():
        # a fragment re-sampled finer (breakage.resample) has nodes of its own: none match, all start anew
        dist, idx = tree.query(g.particle.body_to_grid(g.nodes), distance_upper_bound=1e-6 * h)
        match[i] = np.where(np.isfinite(dist), idx, -1)
    all_geoms = dict(geoms)
    all_geoms.update(frags)
    out = {}
    p_pose = pose_of(parent_id)

    def slab(key):
        if key not in out:
            n = sum(size for _, size in _slab_layout(key, all_geoms).values())
            out[key] = (np.zeros((n, 6)), np.full(n, _NO_STAMP, dtype=np.int64))
        return out[key]

    def pair_key(kind, body, other):
        if kind == 1:
            return (1, body, other)
        return (0, min(body, other), max(body, other))

    for key, (hbuf, stamp) in hist.items():
        kind, a, b = key
        if parent_id not in (a, b) or not np.any(stamp == step):
            continue
        other = b if a == parent_id else a
        lay = _slab_layout(key, geoms)
        # the parent's nodes: to the fragments that keep them
        off, size = lay[parent_id]
        ph, ps = hbuf[off:off + size], stamp[off:off + size]
        for i, m in match.items():
            keep = (m >= 0) & (ps[np.maximum(m, 0)] == step)
            if not np.any(keep):
                continue
            nk = pair_key(kind, i, other)
            fh, fs = slab(nk)
            o, _ = _slab_layout(nk, all_geoms)[i]
            dst = o + np.flatnonzero(keep)
            fh[dst] = ph[m[keep]]
            fs[dst] = step
        if kind == 1:
            continue
        # the other body's nodes that touched the parent: to the fragment they are deepest in
        off, size = lay[other]
        live = np.flatnonzero(stamp[off:off + size] == step)
        o_pose = pose_of(other)
        if live.size == 0 or p_pose is None or o_pose is None:
            continue
        world = o_pose[0] + geoms[other].nodes[live] @ o_pose[1].T
        grid = parent.particle.body_to_grid((world - p_pose[0]) @ p_pose[1])
        depth = np.stack([trilinear(g.particle.field, g.particle.field_origin, g.particle.voxel_size, grid)[0]
                          for g in frags.values()])
        best = np.argmax(depth, axis=0)
        for k, i in enumerate(frags):
            sel = live[best == k]
            if sel.size == 0:
                continue
            nk = pair_key(0, i, other)
            fh, fs = slab(nk)
            o, _ = _slab_layout(nk, all_geoms)[other]
            fh[o + sel] = hbuf[off + sel]
            fs[o + sel] = step
    return out
