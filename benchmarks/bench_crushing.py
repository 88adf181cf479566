"""Crushing past the first fracture (issue 12): the single sphere to 0.4 mm, and the convergence of one angular grain.

Run with Debian's interpreter from the repository root::

    /usr/bin/python3 benchmarks/bench_crushing.py                  # all three parts
    /usr/bin/python3 benchmarks/bench_crushing.py single-sphere    # or: convergence, three-particle
    /usr/bin/python3 benchmarks/bench_crushing.py --quick          # short versions (about a minute)
    /usr/bin/python3 benchmarks/bench_crushing.py --figures docs/figures

Parts (one function each, so that ``bench_convergence.py`` can call them):

1. :func:`single_sphere` — the paper's Figs. 8–9: a 0.75 mm sphere at 48 voxels across,
   σ_B = 45 MPa, crushed between plates (2 m/s) until the top plate has travelled
   0.4 mm, standalone engine, breakage on with the default minimum fragment (0.5 % of the
   grain's volume, 64-voxel floor). Targets: the plate force never above 3 × the force at
   the first fracture; the first breakage a split along the loading axis, then
   splitting, chipping and fragmentation; grains + fines = the initial mass to 1e-12 at
   every output row; the energy account closed to 5 % of the work; under 5 minutes.
2. :func:`crushing_convergence` — one angular grain (the first grain of the
   three-particle set-up, the same shape at every resolution) crushed to 0.2 mm at 32,
   48 and 64 voxels, each as an ensemble of eight runs with the grain turned about the
   loading axis (a symmetry of the test: one run past the first fracture is one sample
   of a cascade that is sensitive to rounding). Targets: the ensemble means of the grain
   count (fines excluded), B_r and the largest fragment's mass fraction within 25 %
   between 48 and 64 voxels; force curves alike (the figure of :func:`plot_force_curves`).
   The runs go two at a time, one per core.
3. :func:`three_particle` — the default three-particle run (Figs. 10–21): its grain
   count, smallest mass fraction and B_r at the end, beside the paper's 10 grains and
   1/10 (nothing is tuned to match them).

``--quick``: the sphere at 32 voxels to 0.15 mm; the convergence at 24 and 32 voxels to
0.1 mm, three turns each; the three particles at 24 voxels to 0.15 mm. Timings are of this machine, one
core; nothing here is asserted.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from idem_yade import runner as sim  # noqa: E402
from idem_yade.experiments.setups import SingleSphereSetup  # noqa: E402
from idem_yade.hosts.standalone import StandaloneHost  # noqa: E402
from idem_yade.particles import grains  # noqa: E402
from idem_yade.results import analysis  # noqa: E402
from idem_yade.results.output import Recorder  # noqa: E402

DIAMETER = 0.75e-3  # m, volume-equivalent
STRENGTH = 45e6  # Pa, the validation strength (Figs. 8-9)
ANGULAR = dict(angularity=0.6, elongation=1.25, seed=1000)  # the first grain of ThreeParticleSetup


def angular_particle(voxels):
    """The convergence benchmark's angular grain at ``voxels`` across (the same shape at every resolution).

    Its nodes are placed as the set-ups place them (``SingleSphereSetup.particle``: a
    spacing in metres, the same at every resolution), as for the sphere, so that only the
    image is refined.
    """
    h = DIAMETER / voxels
    return SingleSphereSetup(grain_voxels=voxels).particle(grains.angular_grain(voxels, **ANGULAR), h)


def crush(voxels, travel, out_dir, *, grain="sphere", every=200, azimuth=0.0, **setup_kw):
    """Crush one grain between plates until the top plate has travelled ``travel`` (m); write ``out_dir``.

    Returns a dict of what the run amounts to: ``voxels``, ``steps``, ``seconds``,
    ``first_force`` (N, top plate at the last output row up to the first breakage), ``max_force`` (N),
    ``force_ratio``, ``mechanisms`` (counts), ``first`` (the first event's mechanism and
    whether its fragments sit side by side across the loading axis), ``grains`` (at the
    end, fines excluded), ``largest_fraction`` (largest grain / initial mass), ``fines``
    (fraction of the mass), ``relative_breakage`` (B_r), ``mass_balance`` (largest
    |grains + fines − initial| / initial over the rows), ``energy_residual`` (largest
    |residual| / work over the rows with work), ``floor_binds`` (the voxel floor set a
    minimum fragment), ``out``. ``azimuth``: the grain turned about the loading axis, degrees
    (:func:`turn_about_loading_axis`).
    """
    t0 = time.perf_counter()
    setup = SingleSphereSetup(grain_voxels=voxels, strength=STRENGTH, check_every=every, output_every=every,
                              vtk_every=10**9, **setup_kw)
    particles = [angular_particle(voxels)] if grain == "angular" else None
    host = StandaloneHost(turn_about_loading_axis(setup.build(particles=particles), azimuth))
    with Recorder(out_dir, params=sim.run_params(setup, "standalone") | {"grain": grain}, overwrite=True,
                  h5_every=every, vtk_every=None, shapes=False) as rec:
        n = int(math.ceil(travel / (setup.top_velocity * setup.dt)))
        run = sim.Simulation(host, n, config=sim.breakage_config(setup), check_every=every, output_every=every,
                             recorder=rec, end_time=travel / setup.top_velocity)
        run.run()
    seconds = time.perf_counter() - t0
    ts = analysis.load_timeseries(out_dir)
    force = ts["top_force"]
    first_force = math.nan
    first = {}
    if run.events:
        e0 = run.events[0]
        # the last row at or before the breaking step (a grain breaks at the step its criterion is met,
        # issue 28, which need not be an output row)
        k = int(np.searchsorted(ts["step"], e0.step, side="right")) - 1
        first_force = float(force[k]) if k >= 0 else math.nan
        side_by_side = False
        if len(e0.result.fragments) >= 2:
            a, b = sorted(e0.result.fragments, key=lambda f: -f.mass)[:2]
            d = a.pos - b.pos
            side_by_side = bool(abs(d[2]) < 0.1 * np.linalg.norm(d[:2]))
        first = dict(mechanism=e0.mechanism, pieces=len(e0.fragments), across_loading_axis=side_by_side)
    mechanisms = {}
    for e in run.events:
        mechanisms[e.mechanism] = mechanisms.get(e.mechanism, 0) + 1
    work = ts["energy_wall_work"] + ts["energy_gravity_work"]
    worked = work > 1e-3 * np.nanmax(work) if np.nanmax(work) > 0 else np.zeros(work.size, bool)
    m0 = run.initial_mass
    final = run.host.particles()
    return dict(
        voxels=voxels, grain=grain, travel=float(ts["top_displacement"][-1]), steps=int(ts["step"][-1]),
        seconds=seconds, first_force=first_force, max_force=float(np.nanmax(force)),
        force_ratio=float(np.nanmax(force)) / first_force if first_force > 0 else math.nan,
        mechanisms=mechanisms, first=first, grains=len(final),
        largest_fraction=max((p.mass for p in final.values()), default=0.0) / m0,
        fines=run.fines.mass / m0, relative_breakage=float(ts["relative_breakage"][-1]),
        mass_balance=float(np.abs(ts["mass_balance"]).max()),
        energy_residual=float(np.abs(ts["energy_residual"][worked] / work[worked]).max()) if worked.any() else 0.0,
        floor_binds=bool(run.unresolved), min_fragment=run.min_size, out=str(out_dir),
    )


def single_sphere(voxels=48, travel=0.4e-3, out_dir=None):
    """Part 1: the single sphere of Figs. 8–9 (see the module docstring); returns :func:`crush`'s dict."""
    out_dir = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="single_sphere_"))
    return crush(voxels, travel, out_dir, grain="sphere")


def print_single_sphere(r):
    print(f"1. single sphere (Figs. 8-9), d = {DIAMETER * 1e3:g} mm at {r['voxels']} voxels, σ_B = "
          f"{STRENGTH / 1e6:g} MPa, to {r['travel'] * 1e3:.3f} mm of plate travel")
    print(f"   first fracture {r['first_force']:.2f} N ({r['first'].get('mechanism')}, {r['first'].get('pieces')} pieces,"
          f" side by side across the loading axis: {r['first'].get('across_loading_axis')})")
    print(f"   largest plate force {r['max_force']:.2f} N = {r['force_ratio']:.2f} × the first fracture (target <= 3)")
    print(f"   events: {r['mechanisms']}; {r['grains']} grains at the end, largest {r['largest_fraction']:.3f} of the "
          f"mass, fines {r['fines']:.3f}, B_r = {r['relative_breakage']:.3f}")
    print(f"   mass balance {r['mass_balance']:.1e} (target <= 1e-12); energy residual {r['energy_residual']:.2%} of "
          f"the work (target <= 5 %); minimum fragment d = {r['min_fragment'] * 1e6:.1f} µm"
          f"{' (voxel floor binds)' if r['floor_binds'] else ''}")
    print(f"   {r['steps']:,} steps in {r['seconds']:.0f} s (target < 300 s)")


#: Turns of the grain about the loading axis (degrees) that make the convergence ensemble: eight, all
#: different modulo 90° (a quarter turn permutes the grid's axes exactly, so it repeats a run's first
#: breakages bit for bit)
AZIMUTHS = tuple(11.25 * k for k in range(8))
#: What the convergence compares, ensemble means at each resolution
CONVERGENCE_KEYS = ("grains", "relative_breakage", "largest_fraction")


def turn_about_loading_axis(scene, azimuth):
    """Turn every grain of ``scene`` by ``azimuth`` degrees about the vertical (loading) axis through its centroid.

    Between two horizontal plates under vertical gravity this is a symmetry: the turned
    grain is the same experiment. Only the rounding differs (the grid frame's loads are
    the same numbers turned back), so the spread of what follows is the run's sensitivity
    to its own rounding.
    """
    half = math.radians(azimuth) / 2.0
    turn = np.array([math.cos(half), 0.0, 0.0, math.sin(half)])
    for b in scene.bodies.values():
        w1, v1 = turn[0], turn[1:]
        w2, v2 = b.quat[0], b.quat[1:]
        b.quat = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])
    return scene


def _crush_member(job):
    """One member of the convergence ensemble, in a worker process (one numba thread: the workers share the cores)."""
    import numba

    numba.set_num_threads(1)
    voxels, azimuth, travel, out_dir = job
    r = crush(voxels, travel, out_dir, grain="angular", azimuth=azimuth)
    r["azimuth"] = azimuth
    return r


def _ensemble_row(members):
    """The convergence row of one resolution: ``members`` (dicts of :func:`crush`) and, for each
    measure, its mean (the key itself), ``_sd`` (sample standard deviation), ``_min`` and ``_max``."""
    row = dict(voxels=members[0]["voxels"], travel=float(np.mean([m["travel"] for m in members])), members=members,
               steps=int(np.mean([m["steps"] for m in members])), seconds=float(sum(m["seconds"] for m in members)),
               events=float(np.mean([sum(m["mechanisms"].values()) for m in members])),
               mass_balance=max(m["mass_balance"] for m in members),
               energy_residual=max(m["energy_residual"] for m in members))
    for key in CONVERGENCE_KEYS + ("first_force", "max_force", "fines"):
        v = np.array([m[key] for m in members], dtype=float)
        row[key] = float(v.mean())
        row[f"{key}_sd"] = float(v.std(ddof=1)) if v.size > 1 else 0.0
        row[f"{key}_min"], row[f"{key}_max"] = float(v.min()), float(v.max())
    return row


def crushing_convergence(voxel_list=(32, 48, 64), travel=0.2e-3, out_root=None, *, azimuths=AZIMUTHS, workers=None):
    """Part 2: one angular grain crushed to ``travel`` at each resolution, as an ensemble over ``azimuths``.

    A crushing run past its first fracture is a cascade of breakages, each decided by
    the loads of the moment: its end state (how many pieces, which is the largest) is
    sensitive to rounding, so one run is one sample. Turning the grain about the loading
    axis (:func:`turn_about_loading_axis`), a symmetry of the test, gives as many samples
    of the same experiment; the convergence compares their means. The runs go to
    ``out_root/angular_<voxels>_az<degrees>``, ``workers`` processes at a time (None: one
    per core; 1: in this process).

    Returns one row per resolution (:func:`_ensemble_row`), with ``<key>_vs_finest``: the
    ratio of the means of grains, B_r and the largest fraction to the finest row's.
    """
    root = Path(out_root) if out_root is not None else Path(tempfile.mkdtemp(prefix="crushing_"))
    jobs = [(n, float(az), travel, root / f"angular_{n}_az{az:g}") for n in voxel_list for az in azimuths]
    workers = min(len(jobs), os.cpu_count() or 1) if workers is None else int(workers)
    if workers > 1:
        import concurrent.futures
        import multiprocessing

        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            done = list(pool.map(_crush_member, jobs))
    else:
        done = [dict(crush(n, t, o, grain="angular", azimuth=az), azimuth=az) for n, az, t, o in jobs]
    rows = [_ensemble_row([r for r in done if r["voxels"] == n]) for n in voxel_list]
    ref = rows[-1]
    for r in rows:
        for key in CONVERGENCE_KEYS:
            r[f"{key}_vs_finest"] = r[key] / ref[key] if ref[key] else math.nan
    return rows


def convergence_verdict(rows, *, tol=0.25):
    """``{measure: within tol}`` for the ensemble means of the two finest rows (relative to the finest)."""
    a, b = rows[-2], rows[-1]
    return {key: abs(a[key] - b[key]) <= tol * abs(b[key]) for key in CONVERGENCE_KEYS}


def print_convergence(rows, number=2):
    """Print :func:`crushing_convergence`'s rows as a table headed ``number`` (its place in the script that prints it)."""
    n_members = len(rows[0]["members"])
    print(f"{number}. one angular grain (d = {DIAMETER * 1e3:g} mm) crushed to {rows[0]['travel'] * 1e3:.2f} mm, "
          f"σ_B = {STRENGTH / 1e6:g} MPa, at {', '.join(str(r['voxels']) for r in rows)} voxels; each row the mean "
          f"± standard deviation of {n_members} runs, the grain turned about the loading axis by "
          f"{', '.join(format(m['azimuth'], 'g') for m in rows[0]['members'])}°")
    print(f"{'voxels':>7}{'first F (N)':>12}{'max F (N)':>11}{'grains':>13}{'/finest':>9}{'B_r':>15}{'/finest':>9}"
          f"{'largest':>15}{'/finest':>9}{'fines':>7}{'events':>8}{'steps':>9}{'time (s)':>10}")
    for r in rows:
        print(f"{r['voxels']:>7d}{r['first_force']:>12.2f}{r['max_force']:>11.2f}"
              f"{r['grains']:>7.1f} ± {r['grains_sd']:<3.1f}{r['grains_vs_finest']:>9.2f}"
              f"{r['relative_breakage']:>8.3f} ± {r['relative_breakage_sd']:<4.3f}{r['relative_breakage_vs_finest']:>9.2f}"
              f"{r['largest_fraction']:>8.3f} ± {r['largest_fraction_sd']:<4.3f}{r['largest_fraction_vs_finest']:>9.2f}"
              f"{r['fines']:>7.3f}{r['events']:>8.0f}{r['steps']:>9,d}{r['seconds']:>10.0f}")
    print("each run (grains / B_r / largest):")
    for r in rows:
        cells = "  ".join(f"{m['azimuth']:>3g}°: {m['grains']} / {m['relative_breakage']:.3f} / "
                          f"{m['largest_fraction']:.3f}" for m in r["members"])
        print(f"{r['voxels']:>7d}  {cells}")
    verdict = convergence_verdict(rows)
    print("target: the means of grains, B_r and largest fraction within 25 % between the two finest: "
          + ", ".join(f"{k} {'yes' if ok else 'NO'}" for k, ok in verdict.items()))
    print(f"mass balance ≤ {max(r['mass_balance'] for r in rows):.1e}; energy residual ≤ "
          f"{max(r['energy_residual'] for r in rows):.2%} of the work; time: the sum over a row's runs "
          f"(run two at a time on this machine's two cores)")


def plot_force_curves(rows, path, *, window=10e-6, first=0.05e-3):
    """The top-plate force against travel of the runs of :func:`crushing_convergence`, one PNG, two panels.

    Left: every run up to ``first`` of travel (the first fractures), one colour per
    resolution. Right: over the whole travel, each resolution's ensemble mean of the force
    averaged over windows of ``window`` of travel (m), with the band between its runs'
    smallest and largest window averages.
    """
    from matplotlib.figure import Figure

    from idem_yade.results.palette import GRAIN_PALETTE

    fig = Figure(figsize=(10.0, 4.2), layout="constrained")
    ax0, ax1 = fig.subplots(1, 2, gridspec_kw=dict(width_ratios=(1, 1.6)))
    travel = max(r["travel"] for r in rows)
    edges = np.linspace(0.0, travel, max(1, int(round(travel / window))) + 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    for k, r in enumerate(rows):
        colour = GRAIN_PALETTE[k % 10]
        means = []
        for j, m in enumerate(r["members"]):
            ts = analysis.load_timeseries(m["out"])
            x, f = ts["top_displacement"], ts["top_force"]
            early = x <= first
            ax0.plot(x[early] * 1e3, f[early], lw=0.8, alpha=0.7, color=colour,
                     label=f"{r['voxels']} voxels" if j == 0 else None)
            which = np.clip(np.digitize(x, edges) - 1, 0, centres.size - 1)
            sums = np.bincount(which, weights=f, minlength=edges.size)[: centres.size]
            counts = np.bincount(which, minlength=edges.size)[: centres.size]
            means.append(np.where(counts > 0, sums / np.maximum(counts, 1), np.nan))
        means = np.array(means)
        ax1.fill_between(centres * 1e3, np.nanmin(means, axis=0), np.nanmax(means, axis=0), color=colour, alpha=0.18,
                         lw=0)
        ax1.plot(centres * 1e3, np.nanmean(means, axis=0), color=colour, lw=1.6,
                 label=f"{r['voxels']} voxels: mean of {len(r['members'])} runs")
    ax0.set_title(f"each run, to {first * 1e3:g} mm: the first fractures", fontsize=10)
    ax1.set_title(f"force averaged over {window * 1e6:g} µm of travel: mean and range of the runs", fontsize=10)
    for ax in (ax0, ax1):
        ax.set_xlabel("top-plate travel (mm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    ax0.set_ylabel("top-plate force (N)")
    fig.suptitle(f"One angular grain crushed between plates (σ_B = {STRENGTH / 1e6:g} MPa), the image refined; "
                 "the runs: the grain turned about the loading axis", fontsize=10)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    return Path(path)


def three_particle(out_dir=None, engine="standalone", **params):
    """Part 3: the default three-particle run (paper Figs. 10–21), beside the paper's 10 grains and 1/10.

    Runs :class:`~idem_yade.experiments.setups.ThreeParticleSetup` (defaults, changed by
    ``params``) with the standalone engine, or reads the run already in ``out_dir`` when
    ``engine`` is None. Returns a dict: ``grains`` (at the end, fines excluded),
    ``smallest_fraction`` (the smallest grain over the mass of the original grain it
    came from: the paper's mass fraction, Fig. 15), ``relative_breakage``, ``fines``
    (fraction of the mass), ``events``, ``seconds``, ``out``.
    """
    from idem_yade.experiments.setups import ThreeParticleSetup

    out_dir = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="three_particle_"))
    t0 = time.perf_counter()
    if engine == "standalone":
        sim.run_standalone(ThreeParticleSetup(**params), out_dir, overwrite=True, progress=False, vtk=False)
    seconds = time.perf_counter() - t0
    run = analysis.load_run(out_dir)
    ts, g = run.series, run.grains
    last = g["step"] == ts["step"][-1]
    m0 = dict(zip(run.attrs["original_ids"], run.attrs["original_initial_mass"]))
    frac = [m / m0[int(o)] for m, o in zip(g["mass"][last], g["original_id"][last])]
    return dict(voxels=int(run.params.get("grain_voxels", 0)), strength=float(run.params.get("strength", math.nan)),
                travel=float(ts["top_displacement"][-1]), grains=int(last.sum()),
                smallest_fraction=min(frac) if frac else math.nan,
                relative_breakage=float(ts["relative_breakage"][-1]),
                fines=float(ts["fines_mass"][-1] / np.sum(run.attrs["original_initial_mass"])),
                events=int(run.events["step"].size) if run.events else 0, seconds=seconds, out=str(out_dir))


def print_three_particle(r):
    print(f"3. the three-particle run (σ_B = {r['strength'] / 1e6:g} MPa, {r['voxels']} voxels, to "
          f"{r['travel'] * 1e3:.2f} mm), at the end")
    print(f"{'':>24}{'this run':>12}{'paper':>10}")
    print(f"{'grains (fines excluded)':>24}{r['grains']:>12d}{10:>10d}")
    print(f"{'smallest mass fraction':>24}{r['smallest_fraction']:>12.3f}{0.1:>10.3f}")
    print(f"{'B_r':>24}{r['relative_breakage']:>12.3f}{'—':>10}")
    print(f"{'fines (of the mass)':>24}{r['fines']:>12.3f}{'—':>10}")
    print(f"   {r['events']} breakage events; {r['seconds']:.0f} s")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("part", nargs="?", default="all", choices=("all", "single-sphere", "convergence", "three-particle"))
    ap.add_argument("--quick", action="store_true", help="short versions (about a minute)")
    ap.add_argument("--figures", default=None, help="write the figures here (e.g. docs/figures)")
    ap.add_argument("--out", default=None, help="keep the runs' outputs here (default: a temporary folder)")
    a = ap.parse_args(argv)
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench_crushing_"))
    if a.part in ("all", "single-sphere"):
        r = single_sphere(32, 0.15e-3, out / "single_sphere") if a.quick else single_sphere(out_dir=out / "single_sphere")
        print_single_sphere(r)
        if a.figures:
            from idem_yade.results import plots

            for name, fig in (("single_sphere_force.png", "force_displacement.png"),
                              ("single_sphere_grading.png", "grading_curves.png"),
                              ("single_sphere_energy.png", "energy_account.png")):
                print("wrote", plots.plot_figure(r["out"], fig, Path(a.figures) / name))
    if a.part in ("all", "convergence"):
        rows = crushing_convergence((24, 32), 0.1e-3, out, azimuths=(0.0, 30.0, 60.0)) if a.quick \
            else crushing_convergence(out_root=out)
        print_convergence(rows)
        path = Path(a.figures or out) / "crushing_convergence_force.png"
        print("wrote", plot_force_curves(rows, path))
    if a.part in ("all", "three-particle"):
        kw = dict(grain_voxels=24, target_displacement=0.15e-3) if a.quick else {}
        print_three_particle(three_particle(out / "three_particle", **kw))


if __name__ == "__main__":
    main()
