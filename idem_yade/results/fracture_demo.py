"""The fracture demo figure: the steps of the method drawn on sections of one angular grain.

Contract: :func:`demo_breakage` breaks a seeded angular grain under three oblique loads
(the same shape at every resolution, voxel size = 0.75 mm / ``size``) with
:func:`idem_yade.breakage.break_particle`; :func:`demo_figure` draws the Boussinesq
stress, the Dijkstra path, the sheets and the fragments on sections through the grain
and writes a PNG. ``idem-yade demo out.png`` and ``python3 -m idem_yade.breakage --demo
out.png`` call it.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy import ndimage

from ..breakage import breaker as breakage
from ..breakage.fracture import GrainVoxels, boussinesq_field
from ..particles import grains
from ..particles.particle import ImageParticle

__all__ = ["demo_breakage", "demo_figure", "main"]

log = logging.getLogger(__name__)


def _surface_point(mask, direction):
    """Index of the grain voxel farthest along ``direction`` (ties: first in C order)."""
    idx = np.argwhere(mask)
    return idx[int(np.argmax(idx @ np.asarray(direction, dtype=np.float64)))]


def demo_breakage(*, size=48, seed=3, voxel_size=1e-5):
    """The demo case: an angular grain pressed at its top, resting on two bottom contacts.

    Returns ``(particle, BreakResult, contact_points, contact_forces)`` with the particle
    at the world origin, unrotated (world = grid − centroid, as seen along its axes).
    """
    mask = grains.angular_grain(size, angularity=0.7, elongation=1.4, seed=seed)
    p = ImageParticle.from_mask(mask, voxel_size, density=2650.0)
    h = voxel_size
    rot = p.axes.copy()  # body → world = body → grid: the world is the grid about the centroid
    top = _surface_point(p.mask, (0.15, 0.1, 1.0))
    left = _surface_point(p.mask, (-0.8, 0.1, -1.0))
    right = _surface_point(p.mask, (0.8, -0.1, -1.0))
    pts_grid = p.field_origin + h * np.array([top, left, right], dtype=np.float64)
    pts = pts_grid - p.centroid
    f = 1.0
    forces = np.array([[-0.25 * f, 0.1 * f, -2.0 * f], [0.35 * f, -0.05 * f, 1.0 * f], [-0.1 * f, -0.05 * f, 1.0 * f]])
    forces[1:] *= -forces[0, 2] / forces[1:, 2].sum()
    res = breakage.break_particle(
        p,
        pos=np.zeros(3),
        rot=rot,
        vel=np.zeros(3),
        angvel=np.zeros(3),
        patch_points=pts,
        patch_forces=forces,
        strength=1e-3,
        config=breakage.BreakageConfig(coupling_fraction=0.4),
    )
    return p, res, pts, forces


def demo_figure(out, *, size=48, seed=3):
    """Draw the demo breakage: stress, paths, sheets and fragments on slices (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    p, res, pts, forces = demo_breakage(size=size, seed=seed)
    if not res.broken:
        raise RuntimeError(f"demo grain did not break: {res.reason}")
    grain = GrainVoxels.from_particle(p)
    h = grain.voxel_size
    um = 1e6
    cp = pts + p.centroid  # world = grid − centroid in the demo
    fields = [boussinesq_field(grain.points, cp[[i, j]], forces[[i, j]], min_distance=h) for i, j in res.couples]
    s_boxes = [grain.scatter(f, fill=0.0) for f in fields]
    labels = np.zeros(grain.mask.shape, dtype=np.int64)
    for k, frag in enumerate(res.fragments, start=1):
        idx = np.rint((frag.particle.voxel_centres("grid") - grain.origin) / h).astype(np.int64)
        labels[tuple(idx.T)] = k
    mask_f = grain.mask.astype(np.float64)
    colours = ["#ffffff", "#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c"]
    cmap_frag = ListedColormap(colours[: len(res.fragments) + 1])
    n_sheets = min(len(res.sheets), 2)
    fig, axes = plt.subplots(2, 2 + n_sheets, figsize=(5.0 * (2 + n_sheets), 9.0))

    def section(ax, k, show):
        """Slice through sheet k's spine, spanned by e1 and the sheet normal e3."""
        sheet = res.sheets[k]
        e1, e2, e3 = sheet.frame.T
        o = (sheet.origin - grain.origin) / h
        vmid = float(np.mean(sheet.local(sheet.spine)[:, 1])) / h
        uu = sheet.u / h
        ext = 0.5 * (sheet.v[-1] - sheet.v[0]) / h
        ww = np.arange(-ext, ext + 1)
        U, W = np.meshgrid(uu, ww, indexing="ij")
        coords = np.moveaxis(o + U[..., None] * e1 + vmid * e2 + W[..., None] * e3, -1, 0)
        inside = ndimage.map_coordinates(mask_f, coords, order=1) > 0.5
        if show == "stress":
            val = ndimage.map_coordinates(s_boxes[k], coords, order=1)
            img = np.where(inside, np.log10(np.maximum(val, 1e-300)), np.nan)
            lo, hi = np.nanpercentile(img, [2, 99.5])
            im = ax.pcolormesh(U * h * um, W * h * um, img, cmap="magma", vmin=lo, vmax=hi, shading="auto")
            fig.colorbar(im, ax=ax, label="log10 S (Pa)", shrink=0.75)
        else:
            val = ndimage.map_coordinates(labels.astype(np.float64), coords, order=0)
            ax.pcolormesh(U * h * um, W * h * um, np.where(inside, val, 0), cmap=cmap_frag, vmin=0,
                          vmax=cmap_frag.N - 1, shading="auto")
        hv = sheet.height_at(sheet.u, np.full(sheet.u.shape, vmid * h)) / h
        line = np.stack([o[a] + uu * e1[a] + vmid * e2[a] + hv * e3[a] for a in range(3)])
        on = ndimage.map_coordinates(mask_f, line, order=1) > 0.5
        ax.plot(np.where(on, uu, np.nan) * h * um, hv * h * um, "-", color="cyan", lw=2.5, label="fracture sheet")
        sp = sheet.local(sheet.spine)
        ax.plot(sp[:, 0] * um, sp[:, 2] * um, ".", color="white", mec="k", mew=0.3, ms=5, label="Dijkstra path")
        ax.plot(sp[[0, -1], 0] * um, sp[[0, -1], 2] * um, "o", mfc="none", mec="lime", ms=10, mew=2, label="contacts")
        ax.set_aspect("equal")
        ax.set_xlabel("u along the contact axis (µm)")
        ax.set_ylabel("w along the sheet normal (µm)")
        what = "its Boussinesq stress S (Eq. 13)" if show == "stress" else "the fragments"
        ax.set_title(f"couple {k + 1}, section through the path:\n{what}", fontsize=10)
        if show == "stress":
            ax.legend(loc="lower center", fontsize=7, framealpha=0.7, ncol=3)

    def height_map(ax, k):
        sheet = res.sheets[k]
        hgt = np.where(sheet.inside, sheet.height, np.nan)
        uu, vv = np.meshgrid(sheet.u, sheet.v, indexing="ij")
        sel = sheet.inside
        A = np.c_[uu[sel], vv[sel], np.ones(sel.sum())]
        coef, *_ = np.linalg.lstsq(A, sheet.height[sel], rcond=None)
        dev = (hgt - (coef[0] * uu + coef[1] * vv + coef[2])) * um
        lim = np.nanmax(np.abs(dev))
        im = ax.pcolormesh(uu * um, vv * um, dev, cmap="coolwarm", vmin=-lim, vmax=lim, shading="auto")
        ax.contour(uu * um, vv * um, np.nan_to_num(dev), levels=np.linspace(-lim, lim, 9), colors="k",
                   linewidths=0.4)
        fig.colorbar(im, ax=ax, label="µm", shrink=0.75)
        sp = sheet.local(sheet.spine)
        ax.plot(sp[:, 0] * um, sp[:, 1] * um, "k.", ms=3, label="path")
        ax.set_aspect("equal")
        ax.set_xlabel("u (µm)")
        ax.set_ylabel("v (µm)")
        rng_vox = 2 * lim / (h * um)
        ax.set_title(f"sheet {k + 1} inside the grain: height above its\nbest plane (range {rng_vox:.1f} voxels)",
                     fontsize=10)

    for k in range(n_sheets):
        section(axes[0, k], k, "stress")
        section(axes[1, k], k, "fragments")
    height_map(axes[0, n_sheets], 0)
    if n_sheets > 1:
        height_map(axes[1, n_sheets], 1)
    else:
        axes[1, n_sheets].axis("off")

    # the x–z grid slice through the centroid: total stress with the paths, and fragments
    j = int(round((p.centroid[1] - grain.origin[1]) / h))
    xs = (grain.origin[0] + h * np.arange(grain.mask.shape[0]) - p.centroid[0]) * um
    zs = (grain.origin[2] + h * np.arange(grain.mask.shape[2]) - p.centroid[2]) * um
    total = np.sum(s_boxes, axis=0)[:, j, :].T
    img = np.where(grain.mask[:, j, :].T, np.log10(np.maximum(total, 1e-300)), np.nan)
    lo, hi = np.nanpercentile(img, [2, 99.5])
    ax = axes[0, -1]
    im = ax.pcolormesh(xs, zs, img, cmap="magma", vmin=lo, vmax=hi, shading="auto")
    fig.colorbar(im, ax=ax, label="log10 S, all couples (Pa)", shrink=0.75)
    ax.set_title("x–z slice through the centroid: stress,\npaths (solid within 3 voxels of the slice)", fontsize=10)
    ax2 = axes[1, -1]
    ax2.pcolormesh(xs, zs, labels[:, j, :].T, cmap=cmap_frag, vmin=0, vmax=cmap_frag.N - 1, shading="auto")
    ax2.set_title("x–z slice through the centroid: fragments", fontsize=10)
    y0 = grain.origin[1] + j * h - p.centroid[1]
    for a in (ax, ax2):
        for pp in res.path_points:
            near = np.abs(pp[:, 1] - y0) < 3 * h
            a.plot(pp[:, 0] * um, pp[:, 2] * um, ":", color="cyan", lw=1)
            a.plot(np.where(near, pp[:, 0], np.nan) * um, pp[:, 2] * um, "-", color="cyan", lw=2)
        for x, f in zip(pts, forces):
            d = -f / np.linalg.norm(f) * 0.18 * p.equivalent_diameter
            a.annotate("", xy=(x[0] * um, x[2] * um), xytext=((x[0] + d[0]) * um, (x[2] + d[2]) * um),
                       arrowprops=dict(arrowstyle="->", color="lime", lw=2))
        a.set_aspect("equal")
        a.set_xlabel("x (µm)")
        a.set_ylabel("z (µm)")
    masses = ", ".join(f"{f.mass / p.mass:.0%}" for f in res.fragments)
    fig.suptitle(
        f"Graph-based breakage of an angular grain ({p.n_voxels} voxels, three loads → {len(res.sheets)} couples): "
        f"{res.mechanism} into {len(res.fragments)} fragments ({masses})",
        fontsize=12,
    )
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    t = res.timings
    log.info("%s; stages (s): %s", res.reason, ", ".join(f"{k} {v:.3f}" for k, v in t.items()))
    return Path(out)


def main(argv=None):
    """``python3 -m idem_yade.breakage --demo out.png [--size N] [--seed S]``; returns the exit code."""
    import argparse

    ap = argparse.ArgumentParser(prog="python3 -m idem_yade.breakage", description=main.__doc__)
    ap.add_argument("--demo", metavar="OUT.png", required=True, help="write the demo picture here")
    ap.add_argument("--size", type=int, default=48, help="grain diameter in voxels (default 48)")
    ap.add_argument("--seed", type=int, default=3, help="seed of the angular grain (default 3)")
    args = ap.parse_args(argv)
    demo_figure(args.demo, size=args.size, seed=args.seed)
    print(f"wrote {args.demo}")
    return 0
