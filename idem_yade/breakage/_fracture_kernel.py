"""The numba kernels of the fracture stage, each beside its plain-numpy reference.

Private to :mod:`idem_yade.breakage.fracture`, which checks the inputs, packs the arrays
these read and states the rules they implement; the tests compare every kernel with its
reference (``*_numpy``) or, for Dijkstra, with ``skimage.graph.MCP_Geometric``.

Conventions: "box indices" are fractional indices into a grain's cropped box
(:class:`~idem_yade.breakage.fracture.GrainVoxels`), so one unit is one voxel; a cost
box holds ``C > 0`` on the grain's voxels and ``inf`` outside.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# ---------------------------------------------------------------------------------------
# side of a sheet (Eq. 15)
# ---------------------------------------------------------------------------------------


#: A point this close to a sheet (in its node spacings) is on its upper side: a voxel centre
#: on the sheet (contacts snapped to voxel centres, a sheet along a row of them) goes to the
#: same side whatever the last bits of the rounding, on every machine.
SIDE_TOLERANCE = 1e-9


@numba.njit(cache=True)
def side_kernel(pts, origin, frame, u0, v0, hs, height, out):
    """``out[n] = w_n >= h(u_n, v_n) − SIDE_TOLERANCE · hs`` for grid-frame points (bilinear h, clamped)."""
    tol = SIDE_TOLERANCE * hs
    nu, nv = height.shape
    for n in range(pts.shape[0]):
        dx = pts[n, 0] - origin[0]
        dy = pts[n, 1] - origin[1]
        dz = pts[n, 2] - origin[2]
        u = dx * frame[0, 0] + dy * frame[1, 0] + dz * frame[2, 0]
        v = dx * frame[0, 1] + dy * frame[1, 1] + dz * frame[2, 1]
        w = dx * frame[0, 2] + dy * frame[1, 2] + dz * frame[2, 2]
        fu = min(max((u - u0) / hs, 0.0), nu - 1.0)
        fv = min(max((v - v0) / hs, 0.0), nv - 1.0)
        iu = min(int(fu), max(nu - 2, 0))
        iv = min(int(fv), max(nv - 2, 0))
        tu = fu - iu
        tv = fv - iv
        iu1 = min(iu + 1, nu - 1)
        iv1 = min(iv + 1, nv - 1)
        h0 = height[iu, iv] + tv * (height[iu, iv1] - height[iu, iv])
        h1 = height[iu1, iv] + tv * (height[iu1, iv1] - height[iu1, iv])
        out[n] = w >= h0 + tu * (h1 - h0) - tol


# ---------------------------------------------------------------------------------------
# Boussinesq field (Eq. 13)
# ---------------------------------------------------------------------------------------


@numba.njit(cache=True)
def boussinesq_kernel(x, cp, q, d, radii, out):
    """``out[n] = Σ_c 3 q_c max(cos θ, 0) / (2π max(r, radii_c)²)``; cos θ = 1 at r = 0."""
    inv2pi = 1.0 / (2.0 * math.pi)
    for n in range(x.shape[0]):
        s = 0.0
        for c in range(cp.shape[0]):
            dx = x[n, 0] - cp[c, 0]
            dy = x[n, 1] - cp[c, 1]
            dz = x[n, 2] - cp[c, 2]
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            if r > 0.0:
                cos = (dx * d[c, 0] + dy * d[c, 1] + dz * d[c, 2]) / r
            else:
                cos = 1.0
            if cos > 0.0:
                rr = max(r, radii[c])
                s += 3.0 * q[c] * cos * inv2pi / (rr * rr)
        out[n] = s


def boussinesq_numpy(x, cp, q, d, radii):
    """Plain-numpy reference of :func:`boussinesq_kernel` (returns the field)."""
    out = np.zeros(x.shape[0])
    for c in range(cp.shape[0]):
        dx = x - cp[c]
        r = np.linalg.norm(dx, axis=1)
        cos = np.where(r > 0.0, dx @ d[c] / np.where(r > 0.0, r, 1.0), 1.0)
        rr = np.maximum(r, radii[c])
        out += np.where(cos > 0.0, 3.0 * q[c] * cos / (2.0 * math.pi * rr * rr), 0.0)
    return out


# ---------------------------------------------------------------------------------------
# Dijkstra
# ---------------------------------------------------------------------------------------

#: The 26 neighbour offsets of a voxel.
OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)])


@numba.njit(cache=True)
def dijkstra_kernel(cost, start, goal, offsets, lengths):
    """Bidirectional Dijkstra on a flat cost array whose border cells are all inf.

    Strategy: two searches (from start and from goal; the graph is undirected with
    symmetric weights) on indexed binary heaps with decrease-key, so each node is in a
    heap at most once; the side with the smaller top key advances; the search stops
    when the two top keys add up to at least the best start–goal connection seen, which
    is then the least cost (exact). Per-node state of both sides is interleaved
    (index 2·node + side), so one cache line serves both.
    """
    n = cost.size
    dist = np.full(2 * n, np.inf)
    prev = np.full(2 * n, -1, dtype=np.int32)
    where = np.full(2 * n, -1, dtype=np.int32)  # -1 never seen, -2 settled, else heap slot
    keys = np.empty((2, n))
    nodes = np.empty((2, n), dtype=np.int32)
    size = np.zeros(2, dtype=np.int64)
    if start == goal:
        out = np.empty(1, dtype=np.int64)
        out[0] = start
        return out, 0.0
    dist[2 * start] = 0.0
    dist[2 * goal + 1] = 0.0
    keys[0, 0] = 0.0
    nodes[0, 0] = start
    keys[1, 0] = 0.0
    nodes[1, 0] = goal
    size[0] = 1
    size[1] = 1
    where[2 * start] = 0
    where[2 * goal + 1] = 0
    best = np.inf
    meet = -1
    while size[0] > 0 and size[1] > 0:
        if keys[0, 0] + keys[1, 0] >= best:
            break
        side = 0 if keys[0, 0] <= keys[1, 0] else 1
        other = 1 - side
        d = keys[side, 0]
        u = nodes[side, 0]
        where[2 * u + side] = -2
        # pop: sift the last element down from the root
        sz = size[side] - 1
        if sz > 0:
            key = keys[side, sz]
            node = nodes[side, sz]
            i = 0
            while True:
                left = 2 * i + 1
                if left >= sz:
                    break
                small = left
                if left + 1 < sz and keys[side, left + 1] < keys[side, left]:
                    small = left + 1
                if key <= keys[side, small]:
                    break
                keys[side, i] = keys[side, small]
                nodes[side, i] = nodes[side, small]
                where[2 * nodes[side, i] + side] = i
                i = small
            keys[side, i] = key
            nodes[side, i] = node
            where[2 * node + side] = i
        size[side] = sz
        cu = cost[u]
        for k in range(offsets.size):
            w = u + offsets[k]
            cw = cost[w]
            if not (cw < np.inf):
                continue
            ws = 2 * w + side
            slot = where[ws]
            if slot == -2:
                continue
            nd = d + 0.5 * (cu + cw) * lengths[k]
            if nd < dist[ws]:
                dist[ws] = nd
                prev[ws] = u
                if slot < 0:
                    slot = size[side]
                    size[side] = slot + 1
                # decrease-key: sift up from the slot
                i = slot
                while i > 0:
                    parent = (i - 1) >> 1
                    if keys[side, parent] <= nd:
                        break
                    keys[side, i] = keys[side, parent]
                    nodes[side, i] = nodes[side, parent]
                    where[2 * nodes[side, i] + side] = i
                    i = parent
                keys[side, i] = nd
                nodes[side, i] = w
                where[ws] = i
            dother = dist[2 * w + other]
            if dother < np.inf:
                total = dist[ws] + dother
                if total < best:
                    best = total
                    meet = w
    if meet < 0:
        return np.empty(0, dtype=np.int64), np.inf
    # the forward chain start .. meet, then the backward chain meet .. goal
    nf = 1
    v = meet
    while v != start:
        v = prev[2 * v]
        nf += 1
    nb = 0
    v = meet
    while v != goal:
        v = prev[2 * v + 1]
        nb += 1
    path = np.empty(nf + nb, dtype=np.int64)
    v = meet
    for j in range(nf - 1, -1, -1):
        path[j] = v
        v = prev[2 * v]
    v = meet
    for j in range(nf, nf + nb):
        v = prev[2 * v + 1]
        path[j] = v
    return path, dist[2 * meet] + dist[2 * meet + 1]



# ---------------------------------------------------------------------------------------
# the sheet's plane: mean cost over a section
# ---------------------------------------------------------------------------------------


@numba.njit(cache=True)
def plane_sums_kernel(rel, values, p, q, cos_a, sin_a, width):
    """Per angle k: ``Σ t_n values_n`` and ``Σ t_n`` with the tent weight
    ``t_n = max(0, 1 − |d_n| / width)`` of each point's distance d_n to the plane through
    0 with normal ``cos_a[k] p + sin_a[k] q`` (``rel`` and ``width`` in voxels)."""
    n_ang = cos_a.size
    total = np.zeros(n_ang)
    weight = np.zeros(n_ang)
    inv_w = 1.0 / width
    for n in range(rel.shape[0]):
        a = rel[n, 0] * p[0] + rel[n, 1] * p[1] + rel[n, 2] * p[2]
        b = rel[n, 0] * q[0] + rel[n, 1] * q[1] + rel[n, 2] * q[2]
        v = values[n]
        for k in range(n_ang):
            t = 1.0 - abs(cos_a[k] * a + sin_a[k] * b) * inv_w
            if t > 0.0:
                total[k] += t * v
                weight[k] += t
    return total, weight


def plane_sums_numpy(rel, values, p, q, cos_a, sin_a, width):
    """Plain-numpy reference of :func:`plane_sums_kernel` (every point, every angle)."""
    t = np.maximum(1.0 - np.abs(np.outer(rel @ p, cos_a) + np.outer(rel @ q, sin_a)) / width, 0.0)
    return (t * values[:, None]).sum(axis=0), t.sum(axis=0)


# ---------------------------------------------------------------------------------------
# the cost between voxel centres
# ---------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def sample(cost, cout, x, y, z):
    """Trilinear cost at a box-index point; outside corners take the mean of the cell's
    inside corners (so the grain's surface is sampled at inside values, and outside
    never pulls the sheet), and a cell with no inside corner costs ``cout``."""
    nx, ny, nz = cost.shape
    if not (x >= 0.0 and y >= 0.0 and z >= 0.0 and x <= nx - 1 and y <= ny - 1 and z <= nz - 1):
        return cout
    i = min(int(x), nx - 2)
    j = min(int(y), ny - 2)
    k = min(int(z), nz - 2)
    tx = x - i
    ty = y - j
    tz = z - k
    acc = 0.0
    w_in = 0.0
    s_in = 0.0
    n_in = 0
    for a in range(2):
        wa = tx if a else 1.0 - tx
        for b in range(2):
            wb = ty if b else 1.0 - ty
            for c in range(2):
                wc = tz if c else 1.0 - tz
                v = cost[i + a, j + b, k + c]
                if v < np.inf:
                    acc += wa * wb * wc * v
                    w_in += wa * wb * wc
                    s_in += v
                    n_in += 1
    if n_in == 0:
        return cout
    return acc + (1.0 - w_in) * (s_in / n_in)


@numba.njit(cache=True)
def sample_grad(cost, cout, x, y, z):
    """:func:`sample` and its gradient ``(C, dC/dx, dC/dy, dC/dz)`` (per voxel)."""
    nx, ny, nz = cost.shape
    if not (x >= 0.0 and y >= 0.0 and z >= 0.0 and x <= nx - 1 and y <= ny - 1 and z <= nz - 1):
        return cout, 0.0, 0.0, 0.0
    i = min(int(x), nx - 2)
    j = min(int(y), ny - 2)
    k = min(int(z), nz - 2)
    tx = x - i
    ty = y - j
    tz = z - k
    s_in = 0.0
    n_in = 0
    for a in range(2):
        for b in range(2):
            for c in range(2):
                v = cost[i + a, j + b, k + c]
                if v < np.inf:
                    s_in += v
                    n_in += 1
    if n_in == 0:
        return cout, 0.0, 0.0, 0.0
    fill = s_in / n_in
    val = 0.0
    gx = 0.0
    gy = 0.0
    gz = 0.0
    for a in range(2):
        wa = tx if a else 1.0 - tx
        da = 1.0 if a else -1.0
        for b in range(2):
            wb = ty if b else 1.0 - ty
            db = 1.0 if b else -1.0
            for c in range(2):
                wc = tz if c else 1.0 - tz
                dc = 1.0 if c else -1.0
                v = cost[i + a, j + b, k + c]
                if not (v < np.inf):
                    v = fill
                val += wa * wb * wc * v
                gx += da * wb * wc * v
                gy += wa * db * wc * v
                gz += wa * wb * dc * v
    return val, gx, gy, gz


def sample_numpy(cost, cout, pts):
    """Plain-numpy reference of :func:`sample` at (N, 3) box-index points (the same sums)."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    shape = np.array(cost.shape)
    ok = np.all((pts >= 0.0) & (pts <= shape - 1), axis=1)
    f = np.where(ok[:, None], pts, 0.0)
    i0 = np.minimum(f.astype(np.int64), shape - 2)
    t = f - i0
    acc = np.zeros(len(pts))
    w_in = np.zeros(len(pts))
    s_in = np.zeros(len(pts))
    n_in = np.zeros(len(pts))
    for a in (0, 1):
        wa = t[:, 0] if a else 1.0 - t[:, 0]
        for b in (0, 1):
            wb = t[:, 1] if b else 1.0 - t[:, 1]
            for c in (0, 1):
                wc = t[:, 2] if c else 1.0 - t[:, 2]
                v = cost[i0[:, 0] + a, i0[:, 1] + b, i0[:, 2] + c]
                fin = v < np.inf
                acc += np.where(fin, wa * wb * wc * np.where(fin, v, 0.0), 0.0)
                w_in += np.where(fin, wa * wb * wc, 0.0)
                s_in += np.where(fin, v, 0.0)
                n_in += fin
    out = acc + (1.0 - w_in) * (s_in / np.maximum(n_in, 1))
    return np.where(ok & (n_in > 0), out, cout)


def sample_grad_numpy(cost, cout, pts):
    """Plain-numpy reference of :func:`sample_grad`: ``(C (N,), grad (N, 3))``."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    shape = np.array(cost.shape)
    ok = np.all((pts >= 0.0) & (pts <= shape - 1), axis=1)
    f = np.where(ok[:, None], pts, 0.0)
    i0 = np.minimum(f.astype(np.int64), shape - 2)
    t = f - i0
    corners = np.empty((len(pts), 2, 2, 2))
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                corners[:, a, b, c] = cost[i0[:, 0] + a, i0[:, 1] + b, i0[:, 2] + c]
    fin = np.isfinite(corners)
    n_in = fin.sum(axis=(1, 2, 3))
    fill = np.where(fin, corners, 0.0).sum(axis=(1, 2, 3)) / np.maximum(n_in, 1)
    v = np.where(fin, corners, fill[:, None, None, None])
    w = [np.stack([1.0 - t[:, a], t[:, a]], axis=1) for a in range(3)]  # (N, 2) weights per axis
    dw = np.array([-1.0, 1.0])
    val = np.einsum("nabc,na,nb,nc->n", v, w[0], w[1], w[2])
    gx = np.einsum("nabc,a,nb,nc->n", v, dw, w[1], w[2])
    gy = np.einsum("nabc,na,b,nc->n", v, w[0], dw, w[2])
    gz = np.einsum("nabc,na,nb,c->n", v, w[0], w[1], dw)
    good = ok & (n_in > 0)
    grad = np.where(good[:, None], np.stack([gx, gy, gz], axis=1), 0.0)
    return np.where(good, val, cout), grad


# ---------------------------------------------------------------------------------------
# the cost anywhere: a cost model
# ---------------------------------------------------------------------------------------
#
# A cost model is the tuple ``cm = (kind, box, maskf, lp, ld, lq, la, par)``:
#   kind  0: trilinear between the voxel costs ``box`` (:func:`sample`); 1: the log
#         stress cost evaluated from the loads themselves (Eq. 13 at the point);
#   box   (bx, by, bz) the voxel costs, inf outside the grain;
#   maskf (bx, by, bz) 1.0 on the grain's voxels, 0.0 outside;
#   lp, ld (C, 3) load points (box indices) and unit directions; lq (C,) magnitudes;
#   la    (C,) patch radii, voxels;
#   par   [cout, eps, log S_hi, log S_lo] with S in N per voxel² (r in voxels).
# A point is inside the grain where the trilinear mask is >= ½; outside, kind 1
# costs ``cout``.

KIND_VOXELS = 0
KIND_STRESS = 1


@numba.njit(cache=True)
def mask_value(maskf, x, y, z):
    """Trilinear interpolation of the 0/1 mask at a box-index point (0 outside the box)."""
    nx, ny, nz = maskf.shape
    if not (x >= 0.0 and y >= 0.0 and z >= 0.0 and x <= nx - 1 and y <= ny - 1 and z <= nz - 1):
        return 0.0
    i = min(int(x), nx - 2)
    j = min(int(y), ny - 2)
    k = min(int(z), nz - 2)
    tx = x - i
    ty = y - j
    tz = z - k
    v = 0.0
    for a in range(2):
        wa = tx if a else 1.0 - tx
        for b in range(2):
            wb = ty if b else 1.0 - ty
            for c in range(2):
                wc = tz if c else 1.0 - tz
                v += wa * wb * wc * maskf[i + a, j + b, k + c]
    return v


@numba.njit(cache=True)
def stress_cost_grad(lp, ld, lq, la, par, x, y, z):
    """The log stress cost and its gradient at a box-index point (inside assumed)."""
    s = 0.0
    gx = 0.0
    gy = 0.0
    gz = 0.0
    k = 3.0 / (2.0 * math.pi)
    for c in range(lp.shape[0]):
        dx = x - lp[c, 0]
        dy = y - lp[c, 1]
        dz = z - lp[c, 2]
        r2 = dx * dx + dy * dy + dz * dz
        r = math.sqrt(r2)
        proj = dx * ld[c, 0] + dy * ld[c, 1] + dz * ld[c, 2]
        if r == 0.0:
            s += k * lq[c] / (la[c] * la[c])
            continue
        if proj <= 0.0:
            continue
        if r > la[c]:
            # S_c = k q proj / r³
            f = k * lq[c] / (r2 * r)
            s += f * proj
            t = 3.0 * proj / r2
            gx += f * (ld[c, 0] - t * dx)
            gy += f * (ld[c, 1] - t * dy)
            gz += f * (ld[c, 2] - t * dz)
        else:
            # S_c = k q proj / (r a²)
            f = k * lq[c] / (r * la[c] * la[c])
            s += f * proj
            t = proj / r2
            gx += f * (ld[c, 0] - t * dx)
            gy += f * (ld[c, 1] - t * dy)
            gz += f * (ld[c, 2] - t * dz)
    eps = par[1]
    lhi = par[2]
    llo = par[3]
    if s <= 0.0 or math.log(s) <= llo:
        return 1.0 + eps, 0.0, 0.0, 0.0
    ls = math.log(s)
    if ls >= lhi:
        return eps, 0.0, 0.0, 0.0
    inv = 1.0 / (lhi - llo)
    g = -inv / s
    return eps + (lhi - ls) * inv, g * gx, g * gy, g * gz


@numba.njit(cache=True)
def stress_cost_only(lp, ld, lq, la, par, x, y, z):
    """The value of :func:`stress_cost_grad` alone (no gradient: the sheet's recursion)."""
    s = 0.0
    k = 3.0 / (2.0 * math.pi)
    for c in range(lp.shape[0]):
        dx = x - lp[c, 0]
        dy = y - lp[c, 1]
        dz = z - lp[c, 2]
        r2 = dx * dx + dy * dy + dz * dz
        if r2 == 0.0:
            s += k * lq[c] / (la[c] * la[c])
            continue
        proj = dx * ld[c, 0] + dy * ld[c, 1] + dz * ld[c, 2]
        if proj <= 0.0:
            continue
        r = math.sqrt(r2)
        if r > la[c]:
            f = k * lq[c] / (r2 * r)
        else:
            f = k * lq[c] / (r * la[c] * la[c])
        s += f * proj
    eps = par[1]
    lhi = par[2]
    llo = par[3]
    if s <= 0.0 or math.log(s) <= llo:
        return 1.0 + eps
    ls = math.log(s)
    if ls >= lhi:
        return eps
    inv = 1.0 / (lhi - llo)
    return eps + (lhi - ls) * inv


@numba.njit(cache=True)
def cost_grad(cm, x, y, z):
    """``(C, dC/dx, dC/dy, dC/dz)`` of the cost model ``cm`` at a box-index point."""
    if cm[0] == KIND_VOXELS:
        return sample_grad(cm[1], cm[7][0], x, y, z)
    if mask_value(cm[2], x, y, z) < 0.5:
        return cm[7][0], 0.0, 0.0, 0.0
    return stress_cost_grad(cm[3], cm[4], cm[5], cm[6], cm[7], x, y, z)


@numba.njit(cache=True)
def cost_value(cm, x, y, z):
    """C of the cost model ``cm`` at a box-index point."""
    if cm[0] == KIND_VOXELS:
        return sample(cm[1], cm[7][0], x, y, z)
    if mask_value(cm[2], x, y, z) < 0.5:
        return cm[7][0]
    return stress_cost_only(cm[3], cm[4], cm[5], cm[6], cm[7], x, y, z)


@numba.njit(cache=True)
def cost_points_kernel(cm, pts, out, grad):
    """C (and its gradient) of ``cm`` at (N, 3) box-index points."""
    for n in range(pts.shape[0]):
        out[n], grad[n, 0], grad[n, 1], grad[n, 2] = cost_grad(cm, pts[n, 0], pts[n, 1], pts[n, 2])


def mask_value_numpy(maskf, pts):
    """Plain-numpy reference of :func:`mask_value` at (N, 3) points."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    shape = np.array(maskf.shape)
    ok = np.all((pts >= 0.0) & (pts <= shape - 1), axis=1)
    f = np.where(ok[:, None], pts, 0.0)
    i0 = np.minimum(f.astype(np.int64), shape - 2)
    t = f - i0
    v = np.zeros(len(pts))
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                w = (t[:, 0] if a else 1 - t[:, 0]) * (t[:, 1] if b else 1 - t[:, 1]) * (t[:, 2] if c else 1 - t[:, 2])
                v += w * maskf[i0[:, 0] + a, i0[:, 1] + b, i0[:, 2] + c]
    return np.where(ok, v, 0.0)


def stress_cost_grad_numpy(lp, ld, lq, la, par, pts):
    """Plain-numpy reference of :func:`stress_cost_grad` at (N, 3) points: ``(C, grad)``."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    k = 3.0 / (2.0 * math.pi)
    s = np.zeros(len(pts))
    g = np.zeros((len(pts), 3))
    for c in range(lp.shape[0]):
        dx = pts - lp[c]
        # Strategy: the sums written out in the kernel's order (a BLAS product may fuse them)
        r2 = dx[:, 0] * dx[:, 0] + dx[:, 1] * dx[:, 1] + dx[:, 2] * dx[:, 2]
        r = np.sqrt(r2)
        proj = dx[:, 0] * ld[c, 0] + dx[:, 1] * ld[c, 1] + dx[:, 2] * ld[c, 2]
        at = r == 0.0
        far = (r > la[c]) & (proj > 0.0) & ~at
        near = (r <= la[c]) & (proj > 0.0) & ~at
        rs = np.where(at, 1.0, r)
        f_far = k * lq[c] / (np.where(at, 1.0, r2) * rs)
        f_near = k * lq[c] / (rs * la[c] * la[c])
        s += np.where(far, f_far * proj, 0.0) + np.where(near, f_near * proj, 0.0)
        s += np.where(at, k * lq[c] / (la[c] * la[c]), 0.0)
        r2s = np.where(at, 1.0, r2)
        g += np.where(far[:, None], f_far[:, None] * (ld[c] - (3.0 * proj / r2s)[:, None] * dx), 0.0)
        g += np.where(near[:, None], f_near[:, None] * (ld[c] - (proj / r2s)[:, None] * dx), 0.0)
    eps, lhi, llo = par[1], par[2], par[3]
    # the C library's log, as numba's math.log (numpy's own may differ in the last bit)
    ls = np.fromiter((math.log(v) for v in np.where(s > 0.0, s, 1.0)), dtype=np.float64, count=s.size)
    low = (s <= 0.0) | (ls <= llo)
    high = ~low & (ls >= lhi)
    mid = ~low & ~high
    inv = 1.0 / (lhi - llo) if lhi > llo else 0.0
    cval = np.where(low, 1.0 + eps, np.where(high, eps, eps + (lhi - ls) * inv))
    grad = np.where(mid[:, None], -g / (np.where(s > 0.0, s, 1.0) * (lhi - llo))[:, None], 0.0)
    return cval, grad


def cost_grad_numpy(cm, pts):
    """Plain-numpy reference of :func:`cost_grad` at (N, 3) points: ``(C (N,), grad (N, 3))``."""
    kind, box, maskf, lp, ld, lq, la, par = cm
    if kind == KIND_VOXELS:
        return sample_numpy(box, par[0], pts), sample_grad_numpy(box, par[0], pts)[1]
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    c, g = stress_cost_grad_numpy(lp, ld, lq, la, par, pts)
    out = mask_value_numpy(maskf, pts) < 0.5
    return np.where(out, par[0], c), np.where(out[:, None], 0.0, g)


# ---------------------------------------------------------------------------------------
# the path as a continuous curve (refinement of the Dijkstra path)
# ---------------------------------------------------------------------------------------


@numba.njit(cache=True)
def polyline_energy(cm, x):
    """``Σ_i ½ (C(x_i) + C(x_{i+1})) |x_{i+1} − x_i|`` (box indices, cost × voxels)."""
    e = 0.0
    c0 = cost_value(cm, x[0, 0], x[0, 1], x[0, 2])
    for i in range(x.shape[0] - 1):
        c1 = cost_value(cm, x[i + 1, 0], x[i + 1, 1], x[i + 1, 2])
        dx = x[i + 1, 0] - x[i, 0]
        dy = x[i + 1, 1] - x[i, 1]
        dz = x[i + 1, 2] - x[i, 2]
        e += 0.5 * (c0 + c1) * math.sqrt(dx * dx + dy * dy + dz * dz)
        c0 = c1
    return e


@numba.njit(cache=True)
def resample_kernel(x, n):
    """``n`` points at equal arc length along the polyline ``x`` (ends kept)."""
    m = x.shape[0]
    arc = np.zeros(m)
    for i in range(1, m):
        d = 0.0
        for a in range(3):
            d += (x[i, a] - x[i - 1, a]) ** 2
        arc[i] = arc[i - 1] + math.sqrt(d)
    out = np.empty((n, 3))
    total = arc[m - 1]
    seg = 0
    for k in range(n):
        s = total * k / (n - 1)
        while seg < m - 2 and arc[seg + 1] < s:
            seg += 1
        span = arc[seg + 1] - arc[seg]
        t = (s - arc[seg]) / span if span > 0.0 else 0.0
        t = min(max(t, 0.0), 1.0)
        for a in range(3):
            out[k, a] = x[seg, a] + t * (x[seg + 1, a] - x[seg, a])
    for a in range(3):
        out[0, a] = x[0, a]
        out[n - 1, a] = x[m - 1, a]
    return out


def resample_numpy(x, n):
    """Plain-numpy reference of :func:`resample_kernel`."""
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(x, axis=0), axis=1))]
    s = arc[-1] * np.arange(n) / (n - 1)
    out = np.stack([np.interp(s, arc, x[:, a]) for a in range(3)], axis=1)
    out[0], out[-1] = x[0], x[-1]
    return out


@numba.njit(cache=True)
def refine_kernel(cm, x0, n_iter, tol):
    """Descend the energy of :func:`polyline_energy` from the polyline ``x0``, its ends fixed.

    Strategy: gradient descent of the interior points, the gradient projected normal to
    the curve (the string method: moving along the curve changes nothing but the
    sampling), with a step that grows by 1.5 after a step that lowers the energy and
    halves after one that does not; a point whose move would leave the grain (trilinear
    mask < ½) stays; after each accepted step the points are spread to equal arc length
    again (kept only if they all stay inside). Stops after ``n_iter`` steps, or when an
    accepted step moves no point by more than ``tol``. Returns ``(points, energy, steps)``.
    """
    maskf = cm[2]
    m = x0.shape[0]
    x = x0.copy()
    e = polyline_energy(cm, x)
    if m < 3:
        return x, e, 0
    c = np.empty(m)
    gc = np.empty((m, 3))
    g = np.zeros((m, 3))
    trial = np.empty((m, 3))
    alpha = 0.25
    it = 0
    while it < n_iter:
        it += 1
        for i in range(m):
            c[i], gc[i, 0], gc[i, 1], gc[i, 2] = cost_grad(cm, x[i, 0], x[i, 1], x[i, 2])
        gmax = 0.0
        lmin = np.inf
        for i in range(1, m - 1):
            l0 = 0.0
            l1 = 0.0
            for a in range(3):
                l0 += (x[i, a] - x[i - 1, a]) ** 2
                l1 += (x[i + 1, a] - x[i, a]) ** 2
            l0 = math.sqrt(l0)
            l1 = math.sqrt(l1)
            lmin = min(lmin, l0, l1)
            tn = 0.0
            for a in range(3):
                t0 = (x[i, a] - x[i - 1, a]) / l0 if l0 > 0.0 else 0.0
                t1 = (x[i + 1, a] - x[i, a]) / l1 if l1 > 0.0 else 0.0
                g[i, a] = 0.5 * gc[i, a] * (l0 + l1) + 0.5 * (c[i - 1] + c[i]) * t0 - 0.5 * (c[i] + c[i + 1]) * t1
                tn += (x[i + 1, a] - x[i - 1, a]) ** 2
            tn = math.sqrt(tn)
            if tn > 0.0:
                dot = 0.0
                for a in range(3):
                    dot += g[i, a] * (x[i + 1, a] - x[i - 1, a]) / tn
                for a in range(3):
                    g[i, a] -= dot * (x[i + 1, a] - x[i - 1, a]) / tn
            gn = math.sqrt(g[i, 0] ** 2 + g[i, 1] ** 2 + g[i, 2] ** 2)
            gmax = max(gmax, gn)
        if gmax == 0.0:
            break
        # the step moves no point by more than half the shortest segment
        step = min(alpha, 0.5 * lmin / gmax)
        for a in range(3):
            trial[0, a] = x[0, a]
            trial[m - 1, a] = x[m - 1, a]
        for i in range(1, m - 1):
            px = x[i, 0] - step * g[i, 0]
            py = x[i, 1] - step * g[i, 1]
            pz = x[i, 2] - step * g[i, 2]
            if mask_value(maskf, px, py, pz) >= 0.5:
                trial[i, 0] = px
                trial[i, 1] = py
                trial[i, 2] = pz
            else:
                for a in range(3):
                    trial[i, a] = x[i, a]
        et = polyline_energy(cm, trial)
        if et < e:
            x[:, :] = trial
            e = et
            alpha = step * 1.5
            spread = resample_kernel(x, m)
            ok = True
            for i in range(m):
                if mask_value(maskf, spread[i, 0], spread[i, 1], spread[i, 2]) < 0.5:
                    ok = False
                    break
            if ok:
                x[:, :] = spread
                e = polyline_energy(cm, x)
            if step * gmax < tol:
                break
        else:
            alpha = step * 0.5
            if alpha * gmax < 1e-3 * tol:
                break
    return x, e, it


def polyline_energy_numpy(cm, x):
    """Plain-numpy reference of :func:`polyline_energy`."""
    c = cost_grad_numpy(cm, x)[0]
    return float(np.sum(0.5 * (c[1:] + c[:-1]) * np.linalg.norm(np.diff(x, axis=0), axis=1)))


def refine_numpy(cm, x0, n_iter, tol):
    """Plain-numpy reference of :func:`refine_kernel` (same steps, vectorised)."""
    maskf = cm[2]
    x = np.array(x0, dtype=np.float64)
    m = x.shape[0]
    e = polyline_energy_numpy(cm, x)
    if m < 3:
        return x, e, 0
    alpha = 0.25
    it = 0
    while it < n_iter:
        it += 1
        c, gc = cost_grad_numpy(cm, x)
        d0 = x[1:-1] - x[:-2]
        d1 = x[2:] - x[1:-1]
        l0 = np.linalg.norm(d0, axis=1)
        l1 = np.linalg.norm(d1, axis=1)
        t0 = d0 / np.where(l0 > 0, l0, 1.0)[:, None]
        t1 = d1 / np.where(l1 > 0, l1, 1.0)[:, None]
        g = (0.5 * gc[1:-1] * (l0 + l1)[:, None] + 0.5 * (c[:-2] + c[1:-1])[:, None] * t0
             - 0.5 * (c[1:-1] + c[2:])[:, None] * t1)
        tau = x[2:] - x[:-2]
        tn = np.linalg.norm(tau, axis=1)
        tau = tau / np.where(tn > 0, tn, 1.0)[:, None]
        g = g - np.sum(g * tau, axis=1)[:, None] * tau
        gmax = float(np.linalg.norm(g, axis=1).max())
        if gmax == 0.0:
            break
        step = min(alpha, 0.5 * float(min(l0.min(), l1.min())) / gmax)
        moved = x[1:-1] - step * g
        keep = mask_value_numpy(maskf, moved) >= 0.5
        trial = x.copy()
        trial[1:-1] = np.where(keep[:, None], moved, x[1:-1])
        et = polyline_energy_numpy(cm, trial)
        if et < e:
            x, e = trial, et
            alpha = step * 1.5
            spread = resample_numpy(x, m)
            if np.all(mask_value_numpy(maskf, spread) >= 0.5):
                x = spread
                e = polyline_energy_numpy(cm, x)
            if step * gmax < tol:
                break
        else:
            alpha = step * 0.5
            if alpha * gmax < 1e-3 * tol:
                break
    return x, e, it


# ---------------------------------------------------------------------------------------
# the sheet's height field (Eq. 14)
# ---------------------------------------------------------------------------------------


@numba.njit(cache=True)
def sheet_kernel(cm, o, e1, e2, e3, u0, v0, nv, wlo, whi, spine_v, spine_w, order, parent, penalty, coupling):
    """The height field of Eq. 14 layer by layer (see :func:`~idem_yade.breakage.fracture.fracture_sheet`)."""
    nu = spine_v.size
    height = np.zeros((nu, nv))
    for t in range(nu):
        iu = order[t]
        ip = parent[t]
        ws = spine_w[iu]
        kmin = int(math.floor(wlo - ws))
        kmax = int(math.ceil(whi - ws))
        nk = kmax - kmin + 1
        ks = -kmin
        js = int(round(spine_v[iu] - v0))
        js = min(max(js, 0), nv - 1)
        u = u0 + iu
        table = np.zeros((nv, nk))
        for j in range(nv):
            v = v0 + j
            # Strategy: from the spine's node, column j can only reach w within |j − js|
            # steps of it; the others keep an infinite energy, so their cost is not needed.
            reach = abs(j - js)
            for kk in range(max(0, ks - reach), min(nk, ks + reach + 1)):
                w = ws + kmin + kk
                x = o[0] + u * e1[0] + v * e2[0] + w * e3[0]
                y = o[1] + u * e1[1] + v * e2[1] + w * e3[1]
                z = o[2] + u * e1[2] + v * e2[2] + w * e3[2]
                c = cost_value(cm, x, y, z)
                if ip >= 0:
                    c += coupling * abs(w - height[ip, j])
                table[j, kk] = c
        height[iu, js] = ws
        back = np.zeros((nv, nk), dtype=np.int8)
        for direction in (1, -1):
            energy = np.full(nk, np.inf)
            energy[ks] = 0.0
            j = js
            while 0 <= j + direction < nv:
                jn = j + direction
                nxt = np.empty(nk)
                for kk in range(nk):
                    best = energy[kk]
                    step = 0
                    if kk > 0 and energy[kk - 1] + penalty < best:
                        best = energy[kk - 1] + penalty
                        step = -1
                    if kk < nk - 1 and energy[kk + 1] + penalty < best:
                        best = energy[kk + 1] + penalty
                        step = 1
                    nxt[kk] = best + table[jn, kk]
                    back[jn, kk] = step
                energy = nxt
                j = jn
            if j == js:
                continue
            # the end with the least cumulative cost; ties go to the flattest (nearest ks)
            kbest = -1
            for kk in range(nk):
                if kbest < 0 or energy[kk] < energy[kbest] or (
                    energy[kk] == energy[kbest] and abs(kk - ks) < abs(kbest - ks)
                ):
                    kbest = kk
            kk = kbest
            while j != js:
                height[iu, j] = ws + kmin + kk
                kk += back[j, kk]
                j -= direction
    return height


def sheet_kernel_numpy(cm, o, e1, e2, e3, u0, v0, nv, wlo, whi, spine_v, spine_w, order, parent, penalty,
                       coupling):
    """Plain-numpy reference of :func:`sheet_kernel` (same arguments, same heights)."""
    nu = spine_v.size
    height = np.zeros((nu, nv))
    for iu, ip in zip(order, parent):
        ws = spine_w[iu]
        kmin = int(math.floor(wlo - ws))
        kmax = int(math.ceil(whi - ws))
        nk = kmax - kmin + 1
        ks = -kmin
        js = min(max(int(round(spine_v[iu] - v0)), 0), nv - 1)
        vv, kk = np.meshgrid(v0 + np.arange(nv), ws + kmin + np.arange(nk), indexing="ij")
        pts = o + (u0 + iu) * e1 + vv[..., None] * e2 + kk[..., None] * e3
        table = cost_grad_numpy(cm, pts.reshape(-1, 3))[0].reshape(nv, nk)
        if ip >= 0:
            table = table + coupling * np.abs(kk - height[ip][:, None])
        height[iu, js] = ws
        for direction in (1, -1):
            energy = np.full(nk, np.inf)
            energy[ks] = 0.0
            back = np.zeros((nv, nk), dtype=np.int64)
            j = js
            while 0 <= j + direction < nv:
                j += direction
                stay = energy
                down = np.r_[np.inf, energy[:-1]] + penalty  # from kk - 1
                up = np.r_[energy[1:], np.inf] + penalty  # from kk + 1
                step = np.where(down < stay, -1, 0)
                best = np.minimum(stay, down)
                step = np.where(up < best, 1, step)
                best = np.minimum(best, up)
                back[j] = step
                energy = best + table[j]
            if j == js:
                continue
            order_k = np.lexsort((np.abs(np.arange(nk) - ks), energy))
            k = int(order_k[0])
            while j != js:
                height[iu, j] = ws + kmin + k
                k += back[j, k]
                j -= direction
    return height
