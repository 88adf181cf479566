"""Plain-numpy reference of the contact model: the same law as the numba kernel, all pairs, no prefilter.

Contract: :class:`ContactModelNumpy` has the interface of
:class:`~idem_yade.mechanics.contact.ContactModel` (``add_body``, ``add_wall``,
``compute``) and returns the same :class:`~idem_yade.mechanics.contact.ContactResult`
(forces, torques, wall forces, energies, critical step); it is slow and simple, for
tests that compare it with the kernel.
"""

from __future__ import annotations

import math

import numpy as np

from .contact import ContactParams, ContactResult, effective_mass, node_areas

__all__ = ["ContactModelNumpy"]


def _rotate_history(t, p, n, spin, dt):
    """Turn tangential forces ``t`` (K, 3) last turned to normals ``p`` onto normals ``n``,
    then about ``n`` by ``dt n·spin`` (Cayley form), keeping their magnitudes (kernel's ``_spring``)."""
    mag0 = np.linalg.norm(t, axis=1)
    c = np.sum(p * n, axis=1)
    v = np.cross(p, n)
    tilt = c > -0.5
    k = np.sum(v * t, axis=1) / (1.0 + np.where(tilt, c, 0.0))
    r = c[:, None] * t + np.cross(v, t) + k[:, None] * v
    t = np.where(tilt[:, None], r, t)
    th = 0.5 * dt * np.sum(spin * n, axis=1)
    q = 1.0 / (1.0 + th * th)
    co = (1.0 - th * th) * q
    si = 2.0 * th * q
    d = np.sum(t * n, axis=1) * (1.0 - co)
    t = co[:, None] * t + si[:, None] * np.cross(n, t) + d[:, None] * n
    t = t - np.sum(t * n, axis=1, keepdims=True) * n
    mag1 = np.linalg.norm(t, axis=1)
    scale = np.where((mag0 > 0.0) & (mag1 > 0.0), mag0 / np.where(mag1 > 0.0, mag1, 1.0), 1.0)
    return np.where((mag0 > 0.0)[:, None], t * scale[:, None], 0.0)


class ContactModelNumpy:
    """Plain-numpy reference of :class:`ContactModel`: the same law, all pairs, no prefilter.

    Same ``add_body``/``add_wall``/``compute`` interface; slow and simple, for tests.
    The tangential history is a dict keyed by (field owner or wall, node owner, node):
    ``(F_t (3,), normal it was turned to (3,))``.
    """

    def __init__(self, params=None):
        self.params = ContactParams() if params is None else params
        self._particles = {}
        self._weights = {}
        self._fields = {}
        self._walls = {}
        self._hist = {}

    def add_body(self, id, particle):
        from ..particles.field import redistance

        self._particles[int(id)] = particle
        self._fields[int(id)] = redistance(particle.field, particle.voxel_size)
        p = self.params
        self._weights[int(id)] = (node_areas(particle) / p.reference_area if p.stiffness == "per_area"
                                  else np.ones(particle.n_nodes))

    def remove_body(self, id):
        del self._particles[int(id)]
        del self._weights[int(id)]
        del self._fields[int(id)]
        self._hist = {k: v for k, v in self._hist.items() if int(id) not in (k[0], k[1])}

    def add_wall(self, id, normal):
        n = np.asarray(normal, dtype=np.float64)
        self._walls[int(id)] = n / np.linalg.norm(n)

    @property
    def ids(self):
        return np.array(list(self._particles), dtype=np.int64)

    @property
    def wall_ids(self):
        return np.array(list(self._walls), dtype=np.int64)

    def _spring(self, keys, n, delta, vrel, kn, ks, mu, dt, spin, grad=1.0):
        """Vectorised node springs; ``keys`` name the histories (Eq. 5, 6, Coulomb).

        ``kn``, ``ks`` (K,) node stiffnesses; ``spin`` (K, 3) mean angular velocity;
        ``grad`` (K,) |∇δ|: the normal force ``kn δ grad`` is the gradient of ``½ kn δ²``.
        """
        fn = kn * delta * grad
        old = [self._hist.get(k) for k in keys]
        t = np.array([(0.0, 0.0, 0.0) if o is None else o[0] for o in old], dtype=np.float64).reshape(-1, 3)
        prev = np.array([tuple(row) if o is None else o[1] for o, row in zip(old, n)], dtype=np.float64).reshape(-1, 3)
        t = _rotate_history(t, prev, n, spin, dt)
        vt = vrel - np.sum(vrel * n, axis=1, keepdims=True) * n
        t = t - (ks * dt)[:, None] * vt
        mag = np.linalg.norm(t, axis=1)
        cap = mu * fn
        slip = mag > cap
        safe_ks = np.where(ks > 0.0, ks, 1.0)
        self._dissipation += float(np.sum(np.where(slip & (ks > 0.0), cap * (mag - cap) / safe_ks, 0.0)))
        t = t * np.where(slip, cap / np.where(mag > 0.0, mag, 1.0), 1.0)[:, None]
        mag = np.minimum(mag, cap)
        self._elastic += float(np.sum(0.5 * kn * delta * delta + np.where(ks > 0.0, 0.5 * mag * mag / safe_ks, 0.0)))
        for k, row, nn in zip(keys, t, n):
            self._new_hist[k] = (tuple(row), tuple(nn))
        return fn[:, None] * n + t

    def compute(self, ids, pos, quat, vel, angvel, wall_pos, wall_vel, dt, *, want_details=False):
        from ..particles.field import trilinear_numpy
        from ..particles.frames import quat_to_matrix

        ids = [int(i) for i in ids]
        pos = np.asarray(pos, dtype=np.float64)
        vel = np.asarray(vel, dtype=np.float64)
        angvel = np.asarray(angvel, dtype=np.float64)
        rot = quat_to_matrix(np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat, axis=1, keepdims=True))
        nb = len(ids)
        wids = list(self._walls)
        wall_pos = np.zeros((0, 3)) if wall_pos is None else np.asarray(wall_pos, dtype=np.float64)
        wall_vel = np.zeros_like(wall_pos) if wall_vel is None else np.asarray(wall_vel, dtype=np.float64)
        force = np.zeros((nb, 3))
        torque = np.zeros((nb, 3))
        wall_force = np.zeros((len(wids), 3))
        kbody = np.zeros(nb)
        self._new_hist = {}
        self._elastic = 0.0
        self._dissipation = 0.0
        n_contact = 0
        max_ov = 0.0
        prm = self.params
        parts = [self._particles[i] for i in ids]
        fields = [self._fields[i] for i in ids]
        weights = [self._weights[i] for i in ids]
        for a in range(nb):
            for b in range(a + 1, nb):
                reach = parts[a].bounding_radius + parts[b].bounding_radius + parts[a].voxel_size + parts[b].voxel_size
                if np.linalg.norm(pos[a] - pos[b]) > reach + prm.margin:
                    continue
                for i, j in ((a, b), (b, a)):
                    pi, pj = parts[i], parts[j]
                    p = pos[j] + pj.nodes @ rot[j].T
                    grid = pi.body_to_grid((p - pos[i]) @ rot[i])
                    d, g = trilinear_numpy(fields[i], pi.field_origin, pi.voxel_size, grid)
                    gw = (g @ pi.axes) @ rot[i].T
                    gn = np.linalg.norm(gw, axis=1)
                    hit = np.flatnonzero((d > 0.0) & (gn > 0.0))
                    if hit.size == 0:
                        continue
                    n = -gw[hit] / gn[hit, None]
                    rj = p[hit] - pos[j]
                    ri = p[hit] - pos[i]
                    v = (vel[j] + np.cross(angvel[j], rj)) - (vel[i] + np.cross(angvel[i], ri))
                    keys = [(ids[i], ids[j], int(k)) for k in hit]
                    w = weights[j][hit]
                    kn, ks = 0.5 * prm.kn * w, 0.5 * prm.ks * w  # half: the pair is seen from both sides
                    spin = np.tile(0.5 * (angvel[i] + angvel[j]), (hit.size, 1))
                    f = self._spring(keys, n, d[hit], v, kn, ks, prm.mu, dt, spin, gn[hit])
                    force[j] += f.sum(axis=0)
                    force[i] -= f.sum(axis=0)
                    torque[j] += np.cross(rj, f).sum(axis=0)
                    torque[i] -= np.cross(ri, f).sum(axis=0)
                    kbody[[i, j]] += np.maximum(kn, ks).sum()
                    n_contact += hit.size
                    max_ov = max(max_ov, float(d[hit].max()))
            for w_, wid in enumerate(wids):
                nw = self._walls[wid]
                r = parts[a].nodes @ rot[a].T
                depth = -((pos[a] + r - wall_pos[w_]) @ nw)
                hit = np.flatnonzero(depth > 0.0)
                if hit.size == 0:
                    continue
                v = vel[a] + np.cross(angvel[a], r[hit]) - wall_vel[w_]
                keys = [(wid, ids[a], int(k)) for k in hit]
                w = weights[a][hit]
                kn, ks = prm.kn * w, prm.ks * w
                spin = np.tile(0.5 * angvel[a], (hit.size, 1))
                f = self._spring(keys, np.tile(nw, (hit.size, 1)), depth[hit], v, kn, ks, prm.wall_friction, dt, spin)
                force[a] += f.sum(axis=0)
                torque[a] += np.cross(r[hit], f).sum(axis=0)
                wall_force[w_] -= f.sum(axis=0)
                kbody[a] += np.maximum(kn, ks).sum()
                n_contact += hit.size
                max_ov = max(max_ov, float(depth[hit].max()))
        self._hist = self._new_hist
        m_eff = np.array([effective_mass(p) for p in parts])
        touching = kbody > 0.0
        dt_c = float(np.sqrt(m_eff[touching] / kbody[touching]).min()) if np.any(touching) else math.inf
        self.body_stiffness = kbody
        return ContactResult(np.array(ids, dtype=np.int64), force, torque, np.array(wids, dtype=np.int64),
                             wall_force, n_contact, 0, 0, max_ov, elastic_energy=self._elastic,
                             friction_dissipation=self._dissipation, dt_critical=dt_c)
