"""Plain-numpy reference of the contact model: the same law as the numba kernel, all pairs, no prefilter.

Contract: :class:`ContactModelNumpy` has the interface of
:class:`~idem_yade.mechanics.contact.ContactModel` (``add_body``, ``add_wall``,
``compute``) and returns the same :class:`~idem_yade.mechanics.contact.ContactResult`;
it is slow and simple, for tests that compare it with the kernel.
"""

from __future__ import annotations

import math

import numpy as np

from .contact import ContactParams, ContactResult

__all__ = ["ContactModelNumpy"]

class ContactModelNumpy:
    """Plain-numpy reference of :class:`ContactModel`: the same law, all pairs, no prefilter.

    Same ``add_body``/``add_wall``/``compute`` interface; slow and simple, for tests.
    The tangential history is a dict keyed by (field owner or wall, node owner, node).
    """

    def __init__(self, params=None):
        self.params = ContactParams() if params is None else params
        self._particles = {}
        self._walls = {}
        self._hist = {}

    def add_body(self, id, particle):
        self._particles[int(id)] = particle

    def remove_body(self, id):
        del self._particles[int(id)]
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

    def _spring(self, keys, n, delta, vrel, mu, dt):
        """Vectorised node springs; ``keys`` name the histories (Eq. 5, 6, Coulomb)."""
        p = self.params
        fn = p.kn * delta
        t = np.array([self._hist.get(k, (0.0, 0.0, 0.0)) for k in keys], dtype=np.float64).reshape(-1, 3)
        mag0 = np.linalg.norm(t, axis=1)
        t = t - np.sum(t * n, axis=1, keepdims=True) * n
        mag1 = np.linalg.norm(t, axis=1)
        scale = np.where((mag0 > 0.0) & (mag1 > 0.0), mag0 / np.where(mag1 > 0.0, mag1, 1.0), 1.0)
        t = t * scale[:, None]
        vt = vrel - np.sum(vrel * n, axis=1, keepdims=True) * n
        t = t - p.ks * dt * vt
        mag = np.linalg.norm(t, axis=1)
        cap = mu * fn
        t = t * np.where(mag > cap, cap / np.where(mag > 0.0, mag, 1.0), 1.0)[:, None]
        for k, row in zip(keys, t):
            self._new_hist[k] = tuple(row)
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
        self._new_hist = {}
        n_contact = 0
        max_ov = 0.0
        parts = [self._particles[i] for i in ids]
        for a in range(nb):
            for b in range(a + 1, nb):
                reach = parts[a].bounding_radius + parts[b].bounding_radius + parts[a].voxel_size + parts[b].voxel_size
                if np.linalg.norm(pos[a] - pos[b]) > reach + self.params.margin:
                    continue
                for i, j in ((a, b), (b, a)):
                    pi, pj = parts[i], parts[j]
                    p = pos[j] + pj.nodes @ rot[j].T
                    grid = pi.body_to_grid((p - pos[i]) @ rot[i])
                    d, g = trilinear_numpy(pi.field, pi.field_origin, pi.voxel_size, grid)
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
                    f = self._spring(keys, n, d[hit], v, self.params.mu, dt)
                    force[j] += f.sum(axis=0)
                    force[i] -= f.sum(axis=0)
                    torque[j] += np.cross(rj, f).sum(axis=0)
                    torque[i] -= np.cross(ri, f).sum(axis=0)
                    n_contact += hit.size
                    max_ov = max(max_ov, float(d[hit].max()))
            for w, wid in enumerate(wids):
                nw = self._walls[wid]
                r = parts[a].nodes @ rot[a].T
                depth = -((pos[a] + r - wall_pos[w]) @ nw)
                hit = np.flatnonzero(depth > 0.0)
                if hit.size == 0:
                    continue
                v = vel[a] + np.cross(angvel[a], r[hit]) - wall_vel[w]
                keys = [(wid, ids[a], int(k)) for k in hit]
                f = self._spring(keys, np.tile(nw, (hit.size, 1)), depth[hit], v, self.params.wall_friction, dt)
                force[a] += f.sum(axis=0)
                torque[a] += np.cross(r[hit], f).sum(axis=0)
                wall_force[w] -= f.sum(axis=0)
                n_contact += hit.size
                max_ov = max(max_ov, float(depth[hit].max()))
        self._hist = self._new_hist
        return ContactResult(np.array(ids, dtype=np.int64), force, torque, np.array(wids, dtype=np.int64),
                             wall_force, n_contact, 0, 0, max_ov)
