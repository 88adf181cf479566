"""The numba kernel of the contact step: every node of every candidate pair, in one call.

Private to :mod:`idem_yade.mechanics.contact`, which packs the arrays this reads and
unpacks what it writes; the law it implements is stated there. The plain-numpy
reference is :class:`idem_yade.mechanics.contact_numpy.ContactModelNumpy`; the tests compare
the two.
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np

# Threads: numba's OpenMP layer (its default here) leaves its threads spinning after each
# parallel step, which starves the serial parts of the step and every other process on a
# shared machine (measured: 2 threads 4x slower than one, and YADE's NewtonIntegrator 1000x
# slower in the same process). The work-queue layer sleeps instead. An explicit
# NUMBA_THREADING_LAYER is respected.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

from ..particles.field import OUTSIDE, trilinear_point

# status codes of the kernel
_OK = 0
_REBUILD = 1
_BAD_BODY = 2
_BAD_WALL = 3

# columns of the packed per-body arrays
# bint: node_start, node_end, cluster_start, cluster_end, field_offset, nx, ny, nz
# bflt: goff (3) = centroid - field_origin (grid frame), inv_h, lipschitz, radius, m_eff,
#   volume (m³) and the strength the criterion watch compares with (Pa; inf: not watched)
# nodes: x, y, z (body frame, m), stiffness weight w
# bout (out): summed node stiffness k_b, then, on an updating step, the position (3) and
#   rotation matrix (9, row-major) the forces were computed at, then the first moment of
#   the node forces about the centroid, sym Σ f ⊗ (p − x) (N·m: xx, yy, zz, xy, xz, yz)
# (Strategy: numba's dispatcher costs ~0.2 µs per array argument of every call, so per-body
# and per-node columns share arrays instead of adding arguments.)
_NO_STAMP = -(2**62)

# slots of fpar (float parameters in, results out)
F_KN, F_KS, F_MU, F_MU_WALL, F_DT, F_HALF_SKIN, F_MAX_OVERLAP, F_ELASTIC, F_DISSIPATION, F_DT_CRIT, F_RATIO = range(11)
N_FPAR = 11
#: columns of bflt: the body's volume and its watched strength; of bout: the first moment
B_VOLUME, B_STRENGTH, B_MOMENT = 7, 8, 13
N_BFLT, N_BOUT = 9, 19
#: criterion codes of the watch (ipar[5]): none, Tresca (the paper's "both", and
#: "tresca"), von Mises ("von_mises", and "either": σ_v ≥ σ_T always)
CRIT_NONE, CRIT_TRESCA, CRIT_VON_MISES = 0, 1, 2

# columns of the per-pair output rows (pout): force (3) and torque (3) on the pair's first
# body, then on the second (a wall pair: the force the wall receives in 6-8); the springs'
# summed stiffness; elastic energy and slip work; the largest overlap; counts of springs,
# field queries and records
P_K, P_ENERGY, P_MAXOV, P_NCONTACT, P_NQUERY, P_NREC = 12, 13, 15, 16, 17, 18
# then the first moment of the node forces (6, bout's order) on the first body, on the second
P_MOMENT = 19
POUT = 31
#: pairs are dealt to this many strided chunks, the units of work of the threads
NCHUNK = 256


@numba.njit(cache=True, inline="always")
def _spring(hist, stamp, h, step, update, nx, ny, nz, delta, vx, vy, vz, kn, ks, mu, dt, wx, wy, wz, energy,
            grad=1.0):
    """Force of one node spring: normal (Eq. 5) + tangential with history (Eq. 6), Coulomb cap.

    ``kn``, ``ks`` are this node's stiffnesses (N/m); ``(wx, wy, wz)`` the mean angular
    velocity of the two bodies (rad/s), whose component along the normal spins the
    contact frame. The history row ``hist[h]`` holds the tangential force (N) and the
    normal it was last turned to. ``energy[0]`` gets the elastic energy of the spring
    (J), ``energy[1]`` the work of Coulomb slip this step (J). The normal force is the
    gradient of the potential ``½ kn δ²``: ``kn δ grad`` with ``grad = |∇δ|`` (1 on a
    wall; the re-distanced field's gradient between grains, 1 within a few %).
    """
    fn = kn * delta * grad
    tx = 0.0
    ty = 0.0
    tz = 0.0
    if stamp[h] == step - 1:
        tx = hist[h, 0]
        ty = hist[h, 1]
        tz = hist[h, 2]
        mag0 = math.sqrt(tx * tx + ty * ty + tz * tz)
        if mag0 > 0.0:
            # tilt (Eq. 6): the rotation that takes the previous normal p onto n, applied to F_t:
            # R t = c t + v × t + v (v · t) / (1 + c), v = p × n, c = p · n
            px = hist[h, 3]
            py = hist[h, 4]
            pz = hist[h, 5]
            c = px * nx + py * ny + pz * nz
            if c > -0.5:
                ax = py * nz - pz * ny
                ay = pz * nx - px * nz
                az = px * ny - py * nx
                k = (ax * tx + ay * ty + az * tz) / (1.0 + c)
                rx = c * tx + (ay * tz - az * ty) + k * ax
                ry = c * ty + (az * tx - ax * tz) + k * ay
                rz = c * tz + (ax * ty - ay * tx) + k * az
                tx = rx
                ty = ry
                tz = rz
            # spin about n by the mean rotation of the two bodies over the step, as YADE's
            # ScGeom; Cayley form: an exact rotation (by 2 atan(θ/2) ≈ θ), no trigonometry
            th = 0.5 * dt * (wx * nx + wy * ny + wz * nz)
            if th != 0.0:
                q = 1.0 / (1.0 + th * th)
                co = (1.0 - th * th) * q
                si = 2.0 * th * q
                d = (tx * nx + ty * ny + tz * nz) * (1.0 - co)
                cx = ny * tz - nz * ty
                cy = nz * tx - nx * tz
                cz = nx * ty - ny * tx
                tx = co * tx + si * cx + d * nx
                ty = co * ty + si * cy + d * ny
                tz = co * tz + si * cz + d * nz
            # round-off (and a flipped normal): into the tangent plane, magnitude kept
            d = tx * nx + ty * ny + tz * nz
            tx -= d * nx
            ty -= d * ny
            tz -= d * nz
            mag1 = math.sqrt(tx * tx + ty * ty + tz * tz)
            if mag1 > 0.0:
                s = mag0 / mag1
                tx *= s
                ty *= s
                tz *= s
    vn = vx * nx + vy * ny + vz * nz
    kdt = ks * dt
    tx -= kdt * (vx - vn * nx)
    ty -= kdt * (vy - vn * ny)
    tz -= kdt * (vz - vn * nz)
    cap = mu * fn
    mag = math.sqrt(tx * tx + ty * ty + tz * tz)
    if mag > cap:
        # Coulomb slip: the spring relaxes to the cap; the work of slip is cap × slip
        # length, slip = (|trial| - cap) / ks (YADE's plastic dissipation)
        if ks > 0.0:
            energy[1] += cap * (mag - cap) / ks
        s = cap / mag
        tx *= s
        ty *= s
        tz *= s
        mag = cap
    energy[0] += 0.5 * kn * delta * delta
    if ks > 0.0:
        energy[0] += 0.5 * mag * mag / ks
    if update:
        hist[h, 0] = tx
        hist[h, 1] = ty
        hist[h, 2] = tz
        hist[h, 3] = nx
        hist[h, 4] = ny
        hist[h, 5] = nz
        stamp[h] = step
    return fn * nx + tx, fn * ny + ty, fn * nz + tz


@numba.njit(cache=True, inline="always")
def _record(rec_int, rec_flt, k, owner, other, kind, fx, fy, fz, px, py, pz, nx, ny, nz, depth):
    """Keep one node spring for the details at row ``k`` (owner body, other body or wall,
    kind 0/1, force on the owner, world point, normal, overlap); rows past the buffer's end
    are dropped (the caller counts them)."""
    if k < rec_int.shape[0]:
        rec_int[k, 0] = owner
        rec_int[k, 1] = other
        rec_int[k, 2] = kind
        rec_flt[k, 0] = fx
        rec_flt[k, 1] = fy
        rec_flt[k, 2] = fz
        rec_flt[k, 3] = px
        rec_flt[k, 4] = py
        rec_flt[k, 5] = pz
        rec_flt[k, 6] = nx
        rec_flt[k, 7] = ny
        rec_flt[k, 8] = nz
        rec_flt[k, 9] = depth


@numba.njit(cache=True, inline="always")
def _moment(out, o, fx, fy, fz, rx, ry, rz):
    """Add sym(f ⊗ r) of one node force ``f`` at lever arm ``r`` to ``out[o:o + 6]`` (xx, yy, zz, xy, xz, yz)."""
    out[o] += fx * rx
    out[o + 1] += fy * ry
    out[o + 2] += fz * rz
    out[o + 3] += 0.5 * (fx * ry + fy * rx)
    out[o + 4] += 0.5 * (fx * rz + fz * rx)
    out[o + 5] += 0.5 * (fy * rz + fz * ry)


@numba.njit(cache=True)
def _nodes_in_body(i, j, si, sj, hbase, rbase, cbase, bint, bflt, axes, nodes, cl, cl_node, pool, hist, stamp,
                   pos, vel, angvel, rot, kn, ks, mu, dt, step, update, want_rec,
                   out, rec_int, rec_flt, cull, travel, recheck, recheck_cl, moments):
    """Nodes of body j in the field of body i; springs act on j (+F) and i (-F).

    Everything goes to the pair's output row ``out`` (:data:`POUT` columns): force and
    torque on j in slot ``sj``, on i in slot ``si``, the springs' stiffness, energies,
    largest overlap and counts; records at rows ``rbase + out[P_NREC]`` of ``rec_*``.

    Each node's stiffness is ``K · w_n / 2``: its weight ``w_n`` (its share of the
    surface over the reference area, or 1 per node), halved because the pair is seen
    from both sides (docs/design.md §4).

    Temporal culling (``cull``): ``travel`` bounds how far any node of j has moved in
    i's frame since the pair list was built. A node found outside i at depth -d, when
    the bound was t0, is skipped while the bound now is below d / lip − t0: it has moved
    by at most t0 + t < d / lip since, so it cannot have reached i's surface. The same
    holds for a whole cluster of j's nodes (``recheck_cl[cbase + k]`` for j's k-th
    cluster): one found out of i's bounding sphere by a distance d, or with all its nodes
    provably outside i's field by d / lip, is skipped the same way; a pair whose clusters
    are all skipped costs a few loads.
    """
    if cull:
        busy = False
        for k in range(bint[j, 3] - bint[j, 2]):
            if travel >= recheck_cl[cbase + k]:
                busy = True
                break
        if not busy:
            return
    # world -> i-grid (index units): f = inv_h (A_i R_i^T (p - x_i) + goff_i)
    inv_h = bflt[i, 3]
    lip = bflt[i, 4]
    rad_i = bflt[i, 5]
    m = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            m[r, c] = axes[i, r, 0] * rot[i, c, 0] + axes[i, r, 1] * rot[i, c, 1] + axes[i, r, 2] * rot[i, c, 2]
    tm = np.empty((3, 3))  # j-body -> i-grid index
    for r in range(3):
        for c in range(3):
            tm[r, c] = inv_h * (m[r, 0] * rot[j, 0, c] + m[r, 1] * rot[j, 1, c] + m[r, 2] * rot[j, 2, c])
    dx = pos[j, 0] - pos[i, 0]
    dy = pos[j, 1] - pos[i, 1]
    dz = pos[j, 2] - pos[i, 2]
    t0 = inv_h * (m[0, 0] * dx + m[0, 1] * dy + m[0, 2] * dz + bflt[i, 0])
    t1 = inv_h * (m[1, 0] * dx + m[1, 1] * dy + m[1, 2] * dz + bflt[i, 1])
    t2 = inv_h * (m[2, 0] * dx + m[2, 1] * dy + m[2, 2] * dz + bflt[i, 2])
    # i-grid gradient -> world: R_i A_i^T
    g = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            g[r, c] = rot[i, r, 0] * axes[i, c, 0] + rot[i, r, 1] * axes[i, c, 1] + rot[i, r, 2] * axes[i, c, 2]
    nx_ = bint[i, 5]
    ny_ = bint[i, 6]
    nz_ = bint[i, 7]
    off = bint[i, 4]
    fld = pool[off : off + nx_ * ny_ * nz_].reshape((nx_, ny_, nz_))
    rj = rot[j]
    node0 = bint[j, 0]
    # the mean angular velocity of the pair spins the contact frames
    mwx = 0.5 * (angvel[i, 0] + angvel[j, 0])
    mwy = 0.5 * (angvel[i, 1] + angvel[j, 1])
    mwz = 0.5 * (angvel[i, 2] + angvel[j, 2])
    khalf_n = 0.5 * kn
    khalf_s = 0.5 * ks
    n_query = 0
    n_contact = 0
    ksum = 0.0
    oj = 6 * sj
    oi = 6 * si
    energy = out[P_ENERGY:P_ENERGY + 2]
    c0 = bint[j, 2]
    for c in range(bint[j, 2], bint[j, 3]):
        kc = cbase + (c - c0)
        if cull and travel < recheck_cl[kc]:
            continue  # the whole cluster cannot have reached i since it was last found clear of it
        cx = cl[c, 0]
        cy = cl[c, 1]
        cz = cl[c, 2]
        cr = cl[c, 3]
        # cluster centre relative to x_i (world) against i's bounding sphere
        wx = rj[0, 0] * cx + rj[0, 1] * cy + rj[0, 2] * cz + dx
        wy = rj[1, 0] * cx + rj[1, 1] * cy + rj[1, 2] * cz + dy
        wz = rj[2, 0] * cx + rj[2, 1] * cy + rj[2, 2] * cz + dz
        reach = rad_i + cr
        d2 = wx * wx + wy * wy + wz * wz
        if d2 > reach * reach:
            if cull:
                recheck_cl[kc] = math.sqrt(d2) - reach - travel
            continue
        fx = tm[0, 0] * cx + tm[0, 1] * cy + tm[0, 2] * cz + t0
        fy = tm[1, 0] * cx + tm[1, 1] * cy + tm[1, 2] * cz + t1
        fz = tm[2, 0] * cx + tm[2, 1] * cy + tm[2, 2] * cz + t2
        dc, _, _, _ = trilinear_point(fld, 0.0, 0.0, 0.0, 1.0, fx, fy, fz)
        n_query += 1
        if dc != OUTSIDE and dc + lip * cr < 0.0:
            if cull:
                recheck_cl[kc] = -(dc + lip * cr) / lip - travel
            continue  # no node of the cluster can be inside i (|∇D| <= lip)
        # the cluster may be skipped as long as every one of its nodes may (the smallest of
        # their bounds), unless one of them is in contact
        cmin = math.inf
        for n in range(cl_node[c, 0], cl_node[c, 1]):
            h = hbase + (n - node0)
            if cull and travel < recheck[h]:
                if recheck[h] < cmin:
                    cmin = recheck[h]
                continue  # cannot have reached i since it was last found outside
            bx = nodes[n, 0]
            by = nodes[n, 1]
            bz = nodes[n, 2]
            fx = tm[0, 0] * bx + tm[0, 1] * by + tm[0, 2] * bz + t0
            fy = tm[1, 0] * bx + tm[1, 1] * by + tm[1, 2] * bz + t1
            fz = tm[2, 0] * bx + tm[2, 1] * by + tm[2, 2] * bz + t2
            d, gx, gy, gz = trilinear_point(fld, 0.0, 0.0, 0.0, 1.0, fx, fy, fz)
            n_query += 1
            if not d > 0.0:
                if cull:
                    # outside the grid box the padding (>= 3 voxels of background) is a
                    # margin of more than one voxel; inside it, |∇D| <= lip
                    recheck[h] = (1.0 / inv_h if d == OUTSIDE else -d / lip) - travel
                    if recheck[h] < cmin:
                        cmin = recheck[h]
                continue
            cmin = -math.inf  # a node in contact: the cluster is looked at again next step
            # Eq. 1: n = -grad D_i / |grad D_i|, outward of i, in the world frame
            ux = -(g[0, 0] * gx + g[0, 1] * gy + g[0, 2] * gz)
            uy = -(g[1, 0] * gx + g[1, 1] * gy + g[1, 2] * gz)
            uz = -(g[2, 0] * gx + g[2, 1] * gy + g[2, 2] * gz)
            un = math.sqrt(ux * ux + uy * uy + uz * uz)
            if un == 0.0:
                continue
            ux /= un
            uy /= un
            uz /= un
            # |∇D| (``un`` is per grid index): the force is the gradient of ½ k D² (docs/design.md §4)
            gd = un * inv_h
            # node in the world, lever arms from both centroids
            ajx = rj[0, 0] * bx + rj[0, 1] * by + rj[0, 2] * bz
            ajy = rj[1, 0] * bx + rj[1, 1] * by + rj[1, 2] * bz
            ajz = rj[2, 0] * bx + rj[2, 1] * by + rj[2, 2] * bz
            aix = ajx + dx
            aiy = ajy + dy
            aiz = ajz + dz
            # Eq. 7: velocity of j's material point relative to i's at the node
            vx = (vel[j, 0] + angvel[j, 1] * ajz - angvel[j, 2] * ajy) - (vel[i, 0] + angvel[i, 1] * aiz - angvel[i, 2] * aiy)
            vy = (vel[j, 1] + angvel[j, 2] * ajx - angvel[j, 0] * ajz) - (vel[i, 1] + angvel[i, 2] * aix - angvel[i, 0] * aiz)
            vz = (vel[j, 2] + angvel[j, 0] * ajy - angvel[j, 1] * ajx) - (vel[i, 2] + angvel[i, 0] * aiy - angvel[i, 1] * aix)
            w = nodes[n, 3]
            kn_n = khalf_n * w
            ks_n = khalf_s * w
            fx, fy, fz = _spring(hist, stamp, h, step, update, ux, uy, uz, d, vx, vy, vz, kn_n, ks_n, mu, dt,
                                 mwx, mwy, mwz, energy, gd)
            ksum += max(kn_n, ks_n)
            out[oj] += fx
            out[oj + 1] += fy
            out[oj + 2] += fz
            out[oi] -= fx
            out[oi + 1] -= fy
            out[oi + 2] -= fz
            # Eqs. 8-9: torques about each centroid
            out[oj + 3] += ajy * fz - ajz * fy
            out[oj + 4] += ajz * fx - ajx * fz
            out[oj + 5] += ajx * fy - ajy * fx
            out[oi + 3] -= aiy * fz - aiz * fy
            out[oi + 4] -= aiz * fx - aix * fz
            out[oi + 5] -= aix * fy - aiy * fx
            if moments:  # Eq. 10's sum (the criterion watch): the first moment of the force about each centroid
                _moment(out, P_MOMENT + 6 * sj, fx, fy, fz, ajx, ajy, ajz)
                _moment(out, P_MOMENT + 6 * si, -fx, -fy, -fz, aix, aiy, aiz)
            n_contact += 1
            if d > out[P_MAXOV]:
                out[P_MAXOV] = d
            if want_rec:
                _record(rec_int, rec_flt, rbase + int(out[P_NREC]), j, i, 0, fx, fy, fz,
                        pos[j, 0] + ajx, pos[j, 1] + ajy, pos[j, 2] + ajz, ux, uy, uz, d)
                out[P_NREC] += 1.0
        if cull:
            recheck_cl[kc] = cmin
    out[P_K] += ksum
    out[P_NCONTACT] += n_contact
    out[P_NQUERY] += n_query


@numba.njit(cache=True)
def _nodes_on_wall(a, w, hbase, bint, nodes, cl, cl_node, hist, stamp, pos, vel, angvel, rot,
                   wall_normal, wall_pos, wall_vel, kn, ks, mu, dt, step, update, want_rec,
                   out, rec_int, rec_flt, moments):
    """Nodes of body a behind plane wall w; springs act on a (+F) and the wall (-F).

    Into the pair's output row ``out``: force and torque on a in slot 0, the force the wall
    receives in slot 1 (columns 6–8); records at rows ``hbase + out[P_NREC]``.

    Each node's stiffness is ``K · w_n`` (one direction only: a wall has no nodes). The
    wall does not turn: the contact frame spins with half of a's rotation about the
    normal, as YADE's ScGeom does between a body and a wall.
    """
    ra = rot[a]
    nwx = wall_normal[w, 0]
    nwy = wall_normal[w, 1]
    nwz = wall_normal[w, 2]
    # signed height of the centroid above the plane
    s0 = (pos[a, 0] - wall_pos[w, 0]) * nwx + (pos[a, 1] - wall_pos[w, 1]) * nwy + (pos[a, 2] - wall_pos[w, 2]) * nwz
    # plane normal in a's body frame: height of a body point b is s0 + nb . b
    nbx = ra[0, 0] * nwx + ra[1, 0] * nwy + ra[2, 0] * nwz
    nby = ra[0, 1] * nwx + ra[1, 1] * nwy + ra[2, 1] * nwz
    nbz = ra[0, 2] * nwx + ra[1, 2] * nwy + ra[2, 2] * nwz
    mwx = 0.5 * angvel[a, 0]
    mwy = 0.5 * angvel[a, 1]
    mwz = 0.5 * angvel[a, 2]
    node0 = bint[a, 0]
    n_query = 0
    n_contact = 0
    ksum = 0.0
    energy = out[P_ENERGY:P_ENERGY + 2]
    for c in range(bint[a, 2], bint[a, 3]):
        n_query += 1
        if s0 + nbx * cl[c, 0] + nby * cl[c, 1] + nbz * cl[c, 2] > cl[c, 3]:
            continue
        for n in range(cl_node[c, 0], cl_node[c, 1]):
            bx = nodes[n, 0]
            by = nodes[n, 1]
            bz = nodes[n, 2]
            n_query += 1
            depth = -(s0 + nbx * bx + nby * by + nbz * bz)
            if not depth > 0.0:
                continue
            ax = ra[0, 0] * bx + ra[0, 1] * by + ra[0, 2] * bz
            ay = ra[1, 0] * bx + ra[1, 1] * by + ra[1, 2] * bz
            az = ra[2, 0] * bx + ra[2, 1] * by + ra[2, 2] * bz
            vx = vel[a, 0] + angvel[a, 1] * az - angvel[a, 2] * ay - wall_vel[w, 0]
            vy = vel[a, 1] + angvel[a, 2] * ax - angvel[a, 0] * az - wall_vel[w, 1]
            vz = vel[a, 2] + angvel[a, 0] * ay - angvel[a, 1] * ax - wall_vel[w, 2]
            h = hbase + (n - node0)
            wn = nodes[n, 3]
            kn_n = kn * wn
            ks_n = ks * wn
            fx, fy, fz = _spring(hist, stamp, h, step, update, nwx, nwy, nwz, depth, vx, vy, vz, kn_n, ks_n, mu, dt,
                                 mwx, mwy, mwz, energy, 1.0)
            ksum += max(kn_n, ks_n)
            out[0] += fx
            out[1] += fy
            out[2] += fz
            out[3] += ay * fz - az * fy
            out[4] += az * fx - ax * fz
            out[5] += ax * fy - ay * fx
            if moments:
                _moment(out, P_MOMENT, fx, fy, fz, ax, ay, az)
            out[6] -= fx
            out[7] -= fy
            out[8] -= fz
            n_contact += 1
            if depth > out[P_MAXOV]:
                out[P_MAXOV] = depth
            if want_rec:
                _record(rec_int, rec_flt, hbase + int(out[P_NREC]), a, w, 1, fx, fy, fz,
                        pos[a, 0] + ax, pos[a, 1] + ay, pos[a, 2] + az, nwx, nwy, nwz, depth)
                out[P_NREC] += 1.0
    out[P_K] += ksum
    out[P_NCONTACT] += n_contact
    out[P_NQUERY] += n_query


@numba.njit(cache=True)
def _live_slabs(stamp, starts, sizes, step):
    """(P,) bool: whether slab p (``stamp[starts[p]:starts[p] + sizes[p]]``) holds a spring of ``step``."""
    out = np.zeros(starts.shape[0], dtype=np.bool_)
    for p in range(starts.shape[0]):
        for h in range(starts[p], starts[p] + sizes[p]):
            if stamp[h] == step:
                out[p] = True
                break
    return out


@numba.njit(cache=True)
def _prologue(bflt, wall_normal, pos, quat, vel, angvel, wall_pos, wall_vel, ref_pos, ref_quat, ref_wall, fpar, ipar,
              rot, info):
    """State check, rotation matrices and the Verlet-skin test of a contact step.

    Returns ``(go on, mov)``: False with ``info[0]`` set when a state is bad or the pair
    list must be rebuilt; ``mov`` (B, 4) each body's displacement and turn angle since the
    list was built.
    """
    half_skin = fpar[F_HALF_SKIN]
    check_skin = ipar[3] != 0
    nb = pos.shape[0]
    nw = wall_pos.shape[0]
    # motion of each body since the pair list was built: displacement (3) and turn angle
    mov = np.zeros((nb, 4))
    info[0] = _OK
    info[1] = -1
    info[2] = 0
    info[3] = 0
    info[4] = 0
    # state check and rotation matrices (the first bad body is reported)
    bad = np.zeros(nb, dtype=np.bool_)
    for b in range(nb):
        ok = True
        for k in range(3):
            if not (math.isfinite(pos[b, k]) and math.isfinite(vel[b, k]) and math.isfinite(angvel[b, k])):
                ok = False
        qw = quat[b, 0]
        qx = quat[b, 1]
        qy = quat[b, 2]
        qz = quat[b, 3]
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not (ok and math.isfinite(qn) and qn > 0.0):
            bad[b] = True
            continue
        qw /= qn
        qx /= qn
        qy /= qn
        qz /= qn
        rot[b, 0, 0] = 1.0 - 2.0 * (qy * qy + qz * qz)
        rot[b, 0, 1] = 2.0 * (qx * qy - qw * qz)
        rot[b, 0, 2] = 2.0 * (qx * qz + qw * qy)
        rot[b, 1, 0] = 2.0 * (qx * qy + qw * qz)
        rot[b, 1, 1] = 1.0 - 2.0 * (qx * qx + qz * qz)
        rot[b, 1, 2] = 2.0 * (qy * qz - qw * qx)
        rot[b, 2, 0] = 2.0 * (qx * qz - qw * qy)
        rot[b, 2, 1] = 2.0 * (qy * qz + qw * qx)
        rot[b, 2, 2] = 1.0 - 2.0 * (qx * qx + qy * qy)
    for b in range(nb):
        if bad[b]:
            info[0] = _BAD_BODY
            info[1] = b
            return False, mov
    for w in range(nw):
        for k in range(3):
            if not (math.isfinite(wall_pos[w, k]) and math.isfinite(wall_vel[w, k])):
                info[0] = _BAD_WALL
                info[1] = w
                return False, mov
    # Verlet skin: has anything moved (nodes included, through rotation) by half the skin?
    if check_skin:
        far = np.zeros(nb, dtype=np.bool_)
        for b in range(nb):
            ddx = pos[b, 0] - ref_pos[b, 0]
            ddy = pos[b, 1] - ref_pos[b, 1]
            ddz = pos[b, 2] - ref_pos[b, 2]
            # rotation angle between quat and ref_quat from the vector part of q ⊗ conj(q_ref)
            qw = quat[b, 0]
            qx = quat[b, 1]
            qy = quat[b, 2]
            qz = quat[b, 3]
            pw = ref_quat[b, 0]
            px = -ref_quat[b, 1]
            py = -ref_quat[b, 2]
            pz = -ref_quat[b, 3]
            vx = qw * px + qx * pw + qy * pz - qz * py
            vy = qw * py - qx * pz + qy * pw + qz * px
            vz = qw * pz + qx * py - qy * px + qz * pw
            sv = math.sqrt(vx * vx + vy * vy + vz * vz) / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            ang = 2.0 * math.asin(min(sv, 1.0))
            mov[b, 0] = ddx
            mov[b, 1] = ddy
            mov[b, 2] = ddz
            mov[b, 3] = ang
            far[b] = math.sqrt(ddx * ddx + ddy * ddy + ddz * ddz) + bflt[b, 5] * ang > half_skin
        for b in range(nb):
            if far[b]:
                info[0] = _REBUILD
                return False, mov
        for w in range(nw):
            d = ((wall_pos[w, 0] - ref_wall[w, 0]) * wall_normal[w, 0]
                 + (wall_pos[w, 1] - ref_wall[w, 1]) * wall_normal[w, 1]
                 + (wall_pos[w, 2] - ref_wall[w, 2]) * wall_normal[w, 2])
            if abs(d) > half_skin:
                info[0] = _REBUILD
                return False, mov
    return True, mov


@numba.njit(cache=True)
def _pair_chunk(ch, nchunk, bint, bflt, axes, nodes, cl, cl_node, pool, wall_normal, pairs, hist, stamp, pos, vel,
                angvel, wall_pos, wall_vel, rot, rec_int, rec_flt, travel, recheck, pout, mov, kn, ks, mu, mu_wall,
                dt, step, update, want_rec, cull, recheck_cl, moments):
    """The pairs ``ch, ch + nchunk, ...``: each into its own row of ``pout`` (with the first moments if ``moments``)."""
    npairs = pairs.shape[0]
    for p in range(ch, npairs, nchunk):
        a = pairs[p, 0]
        b = pairs[p, 1]
        hbase = pairs[p, 3]
        out = pout[p]
        if pairs[p, 2] == 0:
            if cull:
                # bound on how far any node of one has moved in the other's frame since
                # the pair list was built (from the states, not the velocities):
                # |Δx_b − Δx_a| + θ_b r_b + θ_a (separation + r_b), both directions
                ddx = pos[b, 0] - pos[a, 0]
                ddy = pos[b, 1] - pos[a, 1]
                ddz = pos[b, 2] - pos[a, 2]
                rel = math.sqrt((mov[b, 0] - mov[a, 0]) ** 2 + (mov[b, 1] - mov[a, 1]) ** 2
                                + (mov[b, 2] - mov[a, 2]) ** 2)
                sep = math.sqrt(ddx * ddx + ddy * ddy + ddz * ddz) + rel
                ra = bflt[a, 5]
                rb = bflt[b, 5]
                travel[p] = rel + max(mov[b, 3] * rb + mov[a, 3] * (sep + rb),
                                      mov[a, 3] * ra + mov[b, 3] * (sep + ra))
            # nodes of b in a, then nodes of a in b (Eq. 4 both ways, half the stiffness each)
            cbase = pairs[p, 4]
            _nodes_in_body(a, b, 0, 1, hbase, hbase, cbase, bint, bflt, axes, nodes, cl, cl_node, pool, hist, stamp,
                           pos, vel, angvel, rot, kn, ks, mu, dt, step, update, want_rec,
                           out, rec_int, rec_flt, cull, travel[p], recheck, recheck_cl, moments)
            _nodes_in_body(b, a, 1, 0, hbase + bint[b, 1] - bint[b, 0], hbase, cbase + bint[b, 3] - bint[b, 2],
                           bint, bflt, axes, nodes, cl, cl_node, pool, hist, stamp, pos, vel, angvel, rot, kn, ks,
                           mu, dt, step, update, want_rec, out, rec_int, rec_flt, cull, travel[p], recheck,
                           recheck_cl, moments)
        else:
            _nodes_on_wall(a, b, hbase, bint, nodes, cl, cl_node, hist, stamp, pos, vel, angvel, rot,
                           wall_normal, wall_pos, wall_vel, kn, ks, mu_wall, dt, step, update, want_rec,
                           out, rec_int, rec_flt, moments)


_SQRT3 = math.sqrt(3.0)


@numba.njit(cache=True)
def _principal_spread(sxx, syy, szz, sxy, sxz, syz):
    """``σ_max − σ_min`` of a symmetric 3×3 tensor: its eigenvalues by cyclic Jacobi rotations (exact to round-off).

    Strategy: the closed form (trigonometric) loses half the digits where two eigenvalues
    are equal, which is the two-point load of a grain between plates; Jacobi does not.
    """
    a = np.empty((3, 3))
    a[0, 0] = sxx
    a[1, 1] = syy
    a[2, 2] = szz
    a[0, 1] = a[1, 0] = sxy
    a[0, 2] = a[2, 0] = sxz
    a[1, 2] = a[2, 1] = syz
    scale = abs(sxx) + abs(syy) + abs(szz) + abs(sxy) + abs(sxz) + abs(syz)
    if scale == 0.0:
        return 0.0
    for _sweep in range(32):
        off = abs(a[0, 1]) + abs(a[0, 2]) + abs(a[1, 2])
        if off <= 1e-17 * scale:
            break
        for p in range(2):
            for q in range(p + 1, 3):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                if abs(theta) > 1e150:
                    t = 0.5 / theta
                else:
                    t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                    if theta < 0.0:
                        t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                for k in range(3):
                    akp = a[k, p]
                    akq = a[k, q]
                    a[k, p] = c * akp - sn * akq
                    a[k, q] = sn * akp + c * akq
                for k in range(3):
                    apk = a[p, k]
                    aqk = a[q, k]
                    a[p, k] = c * apk - sn * aqk
                    a[q, k] = sn * apk + c * aqk
    return max(a[0, 0], a[1, 1], a[2, 2]) - min(a[0, 0], a[1, 1], a[2, 2])


@numba.njit(cache=True)
def _criterion_ratio(m, o, volume, strength, crit, exact):
    """σ/σ_B of one body from its first moment ``m[o:o + 6]`` (N·m), volume (m³) and strength (Pa).

    The stress is ``σ = sym Σ f ⊗ (p − x) / V`` (Eq. 10); ``crit`` :data:`CRIT_TRESCA`
    gives ``σ_T / σ_B`` with ``σ_T = ½ (σ_max − σ_min)`` (Eq. 11), :data:`CRIT_VON_MISES`
    ``σ_v / σ_B`` (Eq. 12). Not ``exact``: a Tresca ratio that cannot reach 1 (``σ_v <
    √3 σ_B`` (1 − 10⁻⁶), as ``σ_T ≤ σ_v / √3``) comes back as the bound ``σ_v / (2 σ_B)``
    below it (``σ_T ≥ σ_v / 2``), without the eigenvalues.
    """
    sxx = m[o] / volume
    syy = m[o + 1] / volume
    szz = m[o + 2] / volume
    sxy = m[o + 3] / volume
    sxz = m[o + 4] / volume
    syz = m[o + 5] / volume
    vm = math.sqrt(0.5 * ((sxx - syy) ** 2 + (syy - szz) ** 2 + (szz - sxx) ** 2)
                   + 3.0 * (sxy * sxy + sxz * sxz + syz * syz))
    if crit == CRIT_VON_MISES:
        return vm / strength
    if not exact and vm < _SQRT3 * strength * (1.0 - 1e-6):
        return 0.5 * vm / strength
    return 0.5 * _principal_spread(sxx, syy, szz, sxy, sxz, syz) / strength


@numba.njit(cache=True)
def watched_ratio(bout, bflt, crit):
    """``(largest ratio, its row)`` over the bodies with a finite strength in ``bflt`` (-1: none).

    Exact where the ratio may reach 1; below that a bound under 1 (:func:`_criterion_ratio`).
    """
    best = 0.0
    row = -1
    for b in range(bout.shape[0]):
        s = bflt[b, B_STRENGTH]
        if not (s < math.inf) or not (s > 0.0):
            continue
        r = _criterion_ratio(bout[b], B_MOMENT, bflt[b, B_VOLUME], s, crit, False)
        if row < 0 or r > best:
            best = r
            row = b
    return best, row


@numba.njit(cache=True)
def criterion_ratios(moments, volumes, strengths, crit):
    """(B,) exact criterion ratios σ_T/σ_B or σ_v/σ_B (``crit``) of first moments ``moments`` (B, 6), N·m."""
    out = np.empty(moments.shape[0])
    for b in range(moments.shape[0]):
        out[b] = _criterion_ratio(moments[b], 0, volumes[b], strengths[b], crit, True)
    return out


@numba.njit(cache=True)
def _reduce(pairs, fpar, force, torque, wall_force, bout, bflt, pos, rot, rec_int, rec_flt, info, pout, update,
            want_rec, crit):
    """The pairs' rows into the bodies and walls, in pair order, and the step's totals.

    With a criterion (``crit``, :data:`CRIT_TRESCA` or :data:`CRIT_VON_MISES`), also the
    largest criterion ratio of the watched bodies into ``fpar[F_RATIO]`` and its row into
    ``info[5]`` (-1: none watched) (:func:`watched_ratio`).
    """
    nb = pos.shape[0]
    npairs = pairs.shape[0]
    force[:, :] = 0.0
    torque[:, :] = 0.0
    wall_force[:, :] = 0.0
    for b in range(nb):
        bout[b, 0] = 0.0
        for k in range(6):
            bout[b, B_MOMENT + k] = 0.0
    for w in range(N_FPAR, fpar.shape[0]):
        fpar[w] = 0.0
    n_contact = 0
    n_query = 0
    n_rec = 0
    maxov = 0.0
    e_el = 0.0
    e_slip = 0.0
    for p in range(npairs):
        a = pairs[p, 0]
        b = pairs[p, 1]
        for k in range(3):
            force[a, k] += pout[p, k]
            torque[a, k] += pout[p, 3 + k]
        if crit != CRIT_NONE:
            for k in range(6):
                bout[a, B_MOMENT + k] += pout[p, P_MOMENT + k]
        bout[a, 0] += pout[p, P_K]
        if pairs[p, 2] == 0:
            for k in range(3):
                force[b, k] += pout[p, 6 + k]
                torque[b, k] += pout[p, 9 + k]
            if crit != CRIT_NONE:
                for k in range(6):
                    bout[b, B_MOMENT + k] += pout[p, P_MOMENT + 6 + k]
            bout[b, 0] += pout[p, P_K]
        else:
            for k in range(3):
                wall_force[b, k] += pout[p, 6 + k]
            if fpar.shape[0] > N_FPAR + b:
                fpar[N_FPAR + b] += pout[p, P_K]  # the wall's contact stiffness (wall servos)
        e_el += pout[p, P_ENERGY]
        e_slip += pout[p, P_ENERGY + 1]
        if pout[p, P_MAXOV] > maxov:
            maxov = pout[p, P_MAXOV]
        n_contact += int(pout[p, P_NCONTACT])
        n_query += int(pout[p, P_NQUERY])
        nr = int(pout[p, P_NREC])
        if want_rec and nr > 0:
            # compact the pair's records (rows hbase.. of its slab) to follow the earlier pairs'
            src = pairs[p, 3]
            if src != n_rec:
                for r in range(nr):
                    for k in range(3):
                        rec_int[n_rec + r, k] = rec_int[src + r, k]
                    for k in range(10):
                        rec_flt[n_rec + r, k] = rec_flt[src + r, k]
        n_rec += nr
    # critical step of the bodies in contact: sqrt(m_eff / k), k their summed node stiffness
    dtc = math.inf
    for b in range(nb):
        if bout[b, 0] > 0.0:
            t = math.sqrt(bflt[b, 6] / bout[b, 0])
            if t < dtc:
                dtc = t
    if update:
        for b in range(nb):
            for k in range(3):
                bout[b, 1 + k] = pos[b, k]
                for c in range(3):
                    bout[b, 4 + 3 * k + c] = rot[b, k, c]
    info[2] = n_contact
    info[3] = n_query
    info[4] = n_rec
    fpar[F_RATIO] = 0.0
    info[5] = -1
    if crit != CRIT_NONE:
        r, row = watched_ratio(bout, bflt, crit)
        fpar[F_RATIO] = r
        info[5] = row
    fpar[F_MAX_OVERLAP] = maxov
    fpar[F_ELASTIC] = e_el
    fpar[F_DISSIPATION] = e_slip
    fpar[F_DT_CRIT] = dtc


@numba.njit(cache=True, nogil=True)
def _contact_kernel(bint, bflt, axes, nodes, cl, cl_node, pool, wall_normal,
                    pairs, hist, stamp, pos, quat, vel, angvel, wall_pos, wall_vel,
                    ref_pos, ref_quat, ref_wall, fpar, ipar,
                    rot, force, torque, wall_force, bout,
                    rec_int, rec_flt, info, travel, recheck, pout, recheck_cl):
    """One contact step over all candidate pairs; see ContactModel.compute.

    ``fpar`` (float64, :data:`N_FPAR` + W): ``kn, ks, mu, mu_wall, dt, half_skin`` in; out:
    the largest overlap, the elastic energy of the springs and the work of Coulomb slip
    of this step, the critical time step ``min_b sqrt(m_eff,b / k_b)`` of the bodies
    in contact (``inf`` without contact), the largest criterion ratio of the watched
    bodies (``F_RATIO``, 0 without a watch), and in ``fpar[N_FPAR + w]`` the summed node
    stiffness of wall w's contacts (N/m, for wall servos). ``ipar = (step, update,
    want_rec, check_skin, temporal_culling, criterion code)``; ``info`` (int64, 6)
    receives ``(status, bad_index, n_contact, n_query, n_records, row of the largest
    ratio or -1)``. ``bout`` (B, :data:`N_BOUT`) receives each body's summed node
    stiffness ``Σ max(kn_node, ks_node)`` (N/m) in column 0, on an updating step the
    position and rotation matrix the forces were computed at in columns 1–3 and 4–12,
    and, with a criterion code (a watch), the first moment of its node forces in columns
    13–18 (:data:`B_MOMENT`; zeros without: the sums cost a watch-free step nothing).
    ``pout`` (P, :data:`POUT`) is scratch: one row per pair.
    ``pairs`` rows are ``(a, b, kind, node slab offset, cluster slab offset)``;
    ``recheck``/``recheck_cl`` hold the temporal-culling bounds of each pair's nodes and
    clusters (:func:`_nodes_in_body`).

    Strategy (threads): the pairs are dealt to ``NCHUNK`` strided chunks (so that threads
    get a like mix of costly and cheap pairs); :func:`_contact_kernel_parallel` runs the
    chunks on numba's threads (``prange``), this one in a loop. Every pair writes only its
    own row of ``pout``, its own slab of the histories and of the records, and one thread
    does the whole pair, so a pair's sums do not depend on who computes them. The rows are
    then added to the bodies and walls one after the other, in pair order, and the records
    compacted in pair order: the two kernels give identical results, for any thread count.
    Both release the GIL (``nogil``), so a host may run Python beside them (the YADE
    host's mirrored motion, :class:`idem_yade.hosts.yade_host.YadeHost`).
    """
    kn = fpar[F_KN]
    ks = fpar[F_KS]
    mu = fpar[F_MU]
    mu_wall = fpar[F_MU_WALL]
    dt = fpar[F_DT]
    step = ipar[0]
    update = ipar[1] != 0
    want_rec = ipar[2] != 0
    go, mov = _prologue(bflt, wall_normal, pos, quat, vel, angvel, wall_pos, wall_vel, ref_pos, ref_quat, ref_wall,
                        fpar, ipar, rot, info)
    if not go:
        return
    cull = update and ipar[3] != 0 and ipar[4] != 0
    moments = ipar[5] != CRIT_NONE  # the first moments only for the criterion watch
    npairs = pairs.shape[0]
    for p in range(npairs):
        for k in range(POUT):
            pout[p, k] = 0.0
    nchunk = min(npairs, NCHUNK)
    for ch in range(nchunk):
        _pair_chunk(ch, nchunk, bint, bflt, axes, nodes, cl, cl_node, pool, wall_normal, pairs, hist, stamp, pos, vel,
                    angvel, wall_pos, wall_vel, rot, rec_int, rec_flt, travel, recheck, pout, mov, kn, ks, mu,
                    mu_wall, dt, step, update, want_rec, cull, recheck_cl, moments)
    _reduce(pairs, fpar, force, torque, wall_force, bout, bflt, pos, rot, rec_int, rec_flt, info, pout, update,
            want_rec, ipar[5])


@numba.njit(cache=True, parallel=True, nogil=True)
def _contact_kernel_parallel(bint, bflt, axes, nodes, cl, cl_node, pool, wall_normal,
                             pairs, hist, stamp, pos, quat, vel, angvel, wall_pos, wall_vel,
                             ref_pos, ref_quat, ref_wall, fpar, ipar,
                             rot, force, torque, wall_force, bout,
                             rec_int, rec_flt, info, travel, recheck, pout, recheck_cl):
    """:func:`_contact_kernel` with the pairs' chunks on numba's threads (``prange``); the same results."""
    kn = fpar[F_KN]
    ks = fpar[F_KS]
    mu = fpar[F_MU]
    mu_wall = fpar[F_MU_WALL]
    dt = fpar[F_DT]
    step = ipar[0]
    update = ipar[1] != 0
    want_rec = ipar[2] != 0
    go, mov = _prologue(bflt, wall_normal, pos, quat, vel, angvel, wall_pos, wall_vel, ref_pos, ref_quat, ref_wall,
                        fpar, ipar, rot, info)
    if not go:
        return
    cull = update and ipar[3] != 0 and ipar[4] != 0
    moments = ipar[5] != CRIT_NONE  # the first moments only for the criterion watch
    npairs = pairs.shape[0]
    for p in range(npairs):
        for k in range(POUT):
            pout[p, k] = 0.0
    nchunk = min(npairs, NCHUNK)
    for ch in numba.prange(nchunk):
        _pair_chunk(ch, nchunk, bint, bflt, axes, nodes, cl, cl_node, pool, wall_normal, pairs, hist, stamp, pos, vel,
                    angvel, wall_pos, wall_vel, rot, rec_int, rec_flt, travel, recheck, pout, mov, kn, ks, mu,
                    mu_wall, dt, step, update, want_rec, cull, recheck_cl, moments)
    _reduce(pairs, fpar, force, torque, wall_force, bout, bflt, pos, rot, rec_int, rec_flt, info, pout, update,
            want_rec, ipar[5])
