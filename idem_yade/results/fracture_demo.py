"""The fracture demo figure: the steps of the method drawn on sections of one angular grain.

Contract: :func:`demo_breakage` breaks a seeded angular grain (0.75 mm, the same shape at
every resolution: voxel size = 0.75 mm / ``size``) under three oblique loads with
:func:`idem_yade.breakage.break_particle`, with the stress cost or the uniform one;
:func:`demo_figure` draws the Boussinesq stress on a log colour scale, the paths, the
sheets and the fragments of both on sections through the grain, so the figure shows
what the stress adds to the geodesic, and writes a PNG. ``idem-yade demo out.png`` and
``python3 -m idem_yade.results.fracture_demo --demo out.png`` call it.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
from scipy import ndimage

from ..breakage import breaker as breakage
from ..breakage.fracture import GrainVoxels, boussinesq_field
from ..particles import grains
from ..particles.particle import ImageParticle

__all__ = ["DEMO_DIAMETER", "DEMO_PATCH_RADIUS", "DEMO_MIN_FRAGMENT", "demo_particle", "demo_loads", "demo_breakage",
           "demo_figure", "main"]

log = logging.getLogger(__name__)

#: The demo grain's volume-equivalent diameter, m.
DEMO_DIAMETER = 0.75e-3
#: The radius of its contact patches, m.
DEMO_PATCH_RADIUS = 30e-6
#: Pieces below this fraction of the demo grain join a neighbour (the same physical size at
#: every resolution; ``BreakageConfig.min_fragment_voxels`` is a voxel count).
DEMO_MIN_FRAGMENT = 0.03
#: Directions (grid frame) along which the three loads sit on the grain's surface.
DEMO_DIRECTIONS = np.array([(0.15, 0.1, 1.0), (-0.8, 0.1, -1.0), (0.8, -0.1, -1.0)])


def demo_particle(size=48, *, seed=3, voxel_size=None):
    """The demo grain, ``size`` voxels across its volume-equivalent diameter.

    ``voxel_size`` (m) None → 0.75 mm / ``size`` (the same grain at every resolution).
    """
    mask = grains.angular_grain(size, angularity=0.7, elongation=1.4, seed=seed)
    h = DEMO_DIAMETER / size if voxel_size is None else float(voxel_size)
    return ImageParticle.from_mask(mask, h, density=2650.0)


def _surface_point(p, direction):
    """Grid-frame centre of the grain voxel farthest along ``direction``, about the centroid, m."""
    idx = np.argwhere(p.mask)
    best = idx[int(np.argmax(idx @ np.asarray(direction, dtype=np.float64)))]
    return p.field_origin + p.voxel_size * best - p.centroid


def demo_loads(p, *, total=80.0):
    """The three loads: ``(points (3, 3) m about the centroid, grid axes; forces (3, 3) N on the grain)``.

    A top load of ``total`` newtons pushing down and a little sideways, carried by two
    bottom contacts; the forces balance along the vertical.
    """
    pts = np.array([_surface_point(p, d) for d in DEMO_DIRECTIONS])
    forces = np.array([[-0.25, 0.1, -2.0], [0.35, -0.05, 1.0], [-0.1, -0.05, 1.0]])
    forces[1:] *= -forces[0, 2] / forces[1:, 2].sum()
    forces *= total / np.linalg.norm(forces[0])
    return pts, forces


def demo_breakage(*, size=48, seed=3, voxel_size=None, cost="stress", points=None, particle=None, **config):
    """The demo case: an angular grain pressed at its top, resting on two bottom contacts.

    Parameters
    ----------
    size : int
        Voxels across the grain's diameter.
    seed : int
        Seed of the grain's shape.
    voxel_size : float or None
        m; None → 0.75 mm / ``size``.
    cost : {"stress", "uniform"}
        :attr:`~idem_yade.breakage.BreakageConfig.cost`.
    points : (3, 3) float or None
        Load points about the centroid (grid axes), m; None → :func:`demo_loads`'s.
        Give the points of another resolution to load the same physical points.
    particle : ImageParticle or None
        The grain, if already built by :func:`demo_particle` (``size`` and ``seed``
        are then not used).
    **config
        Further :class:`~idem_yade.breakage.BreakageConfig` fields; by default pieces
        under :data:`DEMO_MIN_FRAGMENT` of the grain join a neighbour.

    Returns
    -------
    ``(particle, BreakResult, load_points, load_forces)``, with the particle at the
    world origin, unrotated (world = grid − centroid, as seen along its axes).
    """
    p = demo_particle(size, seed=seed, voxel_size=voxel_size) if particle is None else particle
    pts, forces = demo_loads(p)
    if points is not None:
        pts = np.asarray(points, dtype=np.float64).reshape(3, 3)
    config.setdefault("min_fragment_voxels", max(1, int(math.ceil(DEMO_MIN_FRAGMENT * p.n_voxels))))
    res = breakage.break_particle(
        p,
        pos=np.zeros(3),
        rot=p.axes.copy(),  # body → world = body → grid: the world is the grid about the centroid
        vel=np.zeros(3),
        angvel=np.zeros(3),
        patch_points=pts,
        patch_forces=forces,
        patch_radii=np.full(3, DEMO_PATCH_RADIUS),
        strength=1e-3,
        config=breakage.BreakageConfig(**{"coupling_fraction": 0.4, "cost": cost, **config}),
    )
    return p, res, pts, forces


def _labels(grain, res):
    labels = np.zeros(grain.mask.shape, dtype=np.int64)
    for k, frag in enumerate(res.fragments, start=1):
        idx = np.rint((frag.particle.voxel_centres("grid") - grain.origin) / grain.voxel_size).astype(np.int64)
        labels[tuple(idx.T)] = k
    return labels


def _sheet_offset(sheet, pts):
    """Signed ``w − h(u, v)`` of grid-frame points (..., 3) for ``sheet``, m."""
    shp = pts.shape[:-1]
    loc = sheet.local(pts.reshape(-1, 3))
    return (loc[:, 2] - sheet.height_at(loc[:, 0], loc[:, 1])).reshape(shp)


def demo_figure(out, *, size=48, seed=3):
    """Draw the demo breakage, stress cost beside uniform cost: stress, paths, sheets, fragments (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    p, res, pts, forces = demo_breakage(size=size, seed=seed, cost="stress")
    _, uni, _, _ = demo_breakage(particle=p, cost="uniform")
    for r, what in ((res, "stress"), (uni, "uniform")):
        if not r.broken:
            raise RuntimeError(f"demo grain did not break with the {what} cost: {r.reason}")
    grain = GrainVoxels.from_particle(p)
    h = grain.voxel_size
    um = 1e6
    loads = res.loads
    total = boussinesq_field(grain.points, loads.points, loads.forces, radii=loads.radii)
    s_box = grain.scatter(total, fill=np.nan)
    lab_s, lab_u = _labels(grain, res), _labels(grain, uni)
    mask_f = grain.mask.astype(np.float64)
    colours = ["#ffffff", "#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c"]
    n_col = max(len(res.fragments), len(uni.fragments)) + 1
    cmap_frag = ListedColormap(colours[:n_col])
    vals = np.log10(total[total > 0])
    lo, hi = np.percentile(vals, [1, 99.9])
    fig, axes = plt.subplots(2, 4, figsize=(21.0, 10.0))

    # the x–z grid slice through the centroid
    j = int(round((p.centroid[1] - grain.origin[1]) / h))
    xs = grain.origin[0] + h * np.arange(grain.mask.shape[0])
    zs = grain.origin[2] + h * np.arange(grain.mask.shape[2])
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    slice_pts = np.stack([X, np.full(X.shape, grain.origin[1] + j * h), Z], axis=-1)
    inside = grain.mask[:, j, :]
    xp, zp = (X - p.centroid[0]) * um, (Z - p.centroid[2]) * um

    def sheet_traces(ax, r, style, colour):
        for sheet in r.sheets:
            g = np.where(inside, _sheet_offset(sheet, slice_pts), np.nan)
            ax.contour(xp, zp, g, levels=[0.0], colors=colour, linestyles=style, linewidths=2.2)

    def paths(ax, r, style, colour, label):
        y0 = grain.origin[1] + j * h
        for k, path in enumerate(r.paths):
            pp = path.points
            near = np.abs(pp[:, 1] - y0) < 3 * h
            ax.plot((pp[:, 0] - p.centroid[0]) * um, (pp[:, 2] - p.centroid[2]) * um, ":", color=colour, lw=1)
            ax.plot(np.where(near, pp[:, 0] - p.centroid[0], np.nan) * um, (pp[:, 2] - p.centroid[2]) * um, style,
                    color=colour, lw=1.6, label=label if k == 0 else None)

    def arrows(ax):
        for x, f in zip(pts, forces):
            d = -f / np.linalg.norm(f) * 0.18 * p.equivalent_diameter
            ax.annotate("", xy=(x[0] * um, x[2] * um), xytext=((x[0] + d[0]) * um, (x[2] + d[2]) * um),
                        arrowprops=dict(arrowstyle="->", color="lime", lw=2))

    def finish(ax, title):
        ax.set_aspect("equal")
        ax.set_xlabel("x (µm)")
        ax.set_ylabel("z (µm)")
        ax.set_title(title, fontsize=10)

    ax = axes[0, 0]
    img = np.where(inside, np.log10(np.maximum(s_box[:, j, :], 1e-300)), np.nan)
    im = ax.pcolormesh(xp, zp, img, cmap="magma", vmin=lo, vmax=hi, shading="auto")
    fig.colorbar(im, ax=ax, label="log10 S (Pa), all loads", shrink=0.75)
    sheet_traces(ax, res, "-", "cyan")
    sheet_traces(ax, uni, "--", "white")
    paths(ax, res, "-", "cyan", "stress cost")
    paths(ax, uni, "-", "white", "uniform cost")
    arrows(ax)
    ax.legend(loc="lower center", fontsize=7, facecolor="0.3", labelcolor="white", framealpha=0.8, ncol=2)
    finish(ax, "x–z slice through the centroid: Boussinesq S (Eq. 13),\nsheets (lines) and paths, stress vs uniform")

    for ax, r, what in ((axes[1, 0], res, "stress cost"), (axes[1, 1], uni, "uniform cost")):
        lab = lab_s if r is res else lab_u
        ax.pcolormesh(xp, zp, lab[:, j, :], cmap=cmap_frag, vmin=0, vmax=cmap_frag.N - 1, shading="auto")
        sheet_traces(ax, r, "-", "k")
        arrows(ax)
        masses = ", ".join(f"{f.mass / p.mass:.0%}" for f in r.fragments)
        finish(ax, f"fragments, {what}: {r.mechanism}\ninto {len(r.fragments)} ({masses})")

    def section(ax, k):
        """Slice through sheet k's spine, spanned by e1 and the sheet normal e3 (stress cost)."""
        sheet = res.sheets[k]
        e1, e2, e3 = sheet.frame.T
        o = (sheet.origin - grain.origin) / h
        vmid = float(np.mean(sheet.local(sheet.spine)[:, 1])) / h
        uu = sheet.u / h
        ext = 0.5 * (sheet.v[-1] - sheet.v[0]) / h
        ww = np.arange(-ext, ext + 1)
        U, W = np.meshgrid(uu, ww, indexing="ij")
        coords = o + U[..., None] * e1 + vmid * e2 + W[..., None] * e3
        inside_s = ndimage.map_coordinates(mask_f, np.moveaxis(coords, -1, 0), order=1) > 0.5
        val = ndimage.map_coordinates(np.nan_to_num(s_box), np.moveaxis(coords, -1, 0), order=1)
        img = np.where(inside_s, np.log10(np.maximum(val, 1e-300)), np.nan)
        im = ax.pcolormesh(U * h * um, W * h * um, img, cmap="magma", vmin=lo, vmax=hi, shading="auto")
        fig.colorbar(im, ax=ax, label="log10 S (Pa)", shrink=0.75)
        grid_pts = grain.origin + h * coords
        for r, style, colour, label in ((res, "-", "cyan", "stress cost"), (uni, "--", "white", "uniform cost")):
            kk = min(k, len(r.sheets) - 1)
            g = np.where(inside_s, _sheet_offset(r.sheets[kk], grid_pts), np.nan)
            ax.contour(U * h * um, W * h * um, g, levels=[0.0], colors=colour, linestyles=style, linewidths=2.2)
            sp = sheet.local(r.paths[kk].points)
            ax.plot(sp[:, 0] * um, sp[:, 2] * um, "-", color=colour, lw=1.2, alpha=0.8,
                    label=f"path and sheet, {label}")
        sp = sheet.local(sheet.spine)
        ax.plot(sp[[0, -1], 0] * um, sp[[0, -1], 2] * um, "o", mfc="none", mec="lime", ms=10, mew=2, label="loads")
        ax.set_aspect("equal")
        ax.set_xlabel("u along the load axis (µm)")
        ax.set_ylabel("w along the sheet normal (µm)")
        ax.set_title(f"couple {k + 1}, section through its path: S on a log scale;\n"
                     "sheets (lines) of the stress and the uniform cost", fontsize=10)
        ax.legend(loc="lower center", fontsize=7, facecolor="0.3", labelcolor="white", framealpha=0.8)

    def height_map(ax, k):
        sheet = res.sheets[k]
        hgt = np.where(sheet.inside, sheet.height, np.nan)
        uu, vv = np.meshgrid(sheet.u, sheet.v, indexing="ij")
        sel = sheet.inside
        A = np.c_[uu[sel], vv[sel], np.ones(sel.sum())]
        coef, *_ = np.linalg.lstsq(A, sheet.height[sel], rcond=None)
        dev = (hgt - (coef[0] * uu + coef[1] * vv + coef[2])) * um
        lim = max(float(np.nanmax(np.abs(dev))), 1e-3)
        im = ax.pcolormesh(uu * um, vv * um, dev, cmap="coolwarm", vmin=-lim, vmax=lim, shading="auto")
        ax.contour(uu * um, vv * um, np.nan_to_num(dev), levels=np.linspace(-lim, lim, 9), colors="k",
                   linewidths=0.4)
        fig.colorbar(im, ax=ax, label="µm", shrink=0.75)
        sp = sheet.local(sheet.spine)
        ax.plot(sp[:, 0] * um, sp[:, 1] * um, "k-", lw=1, label="path")
        ax.set_aspect("equal")
        ax.set_xlabel("u (µm)")
        ax.set_ylabel("v (µm)")
        rms_s = sheet.plane_deviation() / h
        rms_u = uni.sheets[min(k, len(uni.sheets) - 1)].plane_deviation() / h
        ax.set_title(f"sheet {k + 1} (stress cost): height above its best plane;\n"
                     f"rms {rms_s:.1f} voxels (uniform cost: {rms_u:.1f})", fontsize=10)

    n_sheets = min(len(res.sheets), 2)
    for k in range(n_sheets):
        section(axes[0, 1 + k], k)
        height_map(axes[1, 2 + k], k)
    for k in range(n_sheets, 2):
        axes[0, 1 + k].axis("off")
        axes[1, 2 + k].axis("off")
    if n_sheets < 2:
        axes[0, 3].axis("off")
    else:
        axes[0, 3].axis("off")
        axes[0, 3].text(0.0, 0.95, _caption(p, res, uni, h), va="top", ha="left", fontsize=10, wrap=True,
                        transform=axes[0, 3].transAxes)
    fig.suptitle(
        f"Graph-based breakage of an angular grain ({p.n_voxels} voxels, {size} across 0.75 mm; three loads → "
        f"{len(res.sheets)} couples): what the stress adds to the shortest path",
        fontsize=12,
    )
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    t = res.timings
    log.info("%s; stages (s): %s", res.reason, ", ".join(f"{k} {v:.3f}" for k, v in t.items()))
    return Path(out)


def _caption(p, res, uni, h):
    lines = [
        "Cost: C = ε + (ln S_hi − ln S)/(ln S_hi − ln S_lo),",
        "S clipped to its 1st–99th percentiles over the grain;",
        f"S's r clipped at the patch radius ({DEMO_PATCH_RADIUS * 1e6:.0f} µm).",
        "",
        "Uniform cost: C = 1 + ε everywhere — the shortest",
        "path and the flattest sheet (the geodesic reference).",
        "",
    ]
    for k, (s, u) in enumerate(zip(res.sheets, uni.sheets)):
        lines.append(f"sheet {k + 1}: mean C over the plane {s.mean_cost:.2f};")
        lines.append(f"   rms from its plane {s.plane_deviation() / h:.1f} vs {u.plane_deviation() / h:.1f} voxels")
    return "\n".join(lines)


def main(argv=None):
    """``python3 -m idem_yade.results.fracture_demo --demo out.png [--size N] [--seed S]``; returns the exit code."""
    import argparse

    ap = argparse.ArgumentParser(prog="python3 -m idem_yade.results.fracture_demo", description=main.__doc__)
    ap.add_argument("--demo", metavar="OUT.png", required=True, help="write the demo picture here")
    ap.add_argument("--size", type=int, default=48, help="grain diameter in voxels (default 48)")
    ap.add_argument("--seed", type=int, default=3, help="seed of the angular grain (default 3)")
    args = ap.parse_args(argv)
    demo_figure(args.demo, size=args.size, seed=args.seed)
    print(f"wrote {args.demo}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
