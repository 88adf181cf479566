"""The paper's experiments as host-independent scenes (docs/design.md §6, paper §3).

Contract: a frozen ``*Setup`` holds every parameter of one experiment in SI units (with
Table 1 defaults) and builds a :class:`~idem_yade.mechanics.scene.Scene` that the standalone
engine and the YADE host run alike. Nothing here integrates anything.

- :class:`ThreeParticleSetup`: three angular grains of mean diameter 0.75 mm stacked in a
  1 mm × 1 mm × 2.5 mm box, bottom wall fixed, top wall moving down at a constant speed
  to 0.4 mm (Figs. 10–21); its ``orientation_seed`` drives the orientation study
  (Figs. 22–23).
- :class:`SingleSphereSetup`: one sphere crushed between two plates (Figs. 8–9).

Grains start at rest on what holds them (issue 28): the lowest grain's lowest node on
the bottom plate, each next one lowered onto the one below until a node of either would
enter the other (no gap), the top plate on the highest node. The three grains are then
seated (``seating``, :func:`~idem_yade.experiments.seating.seat_stack`): they settle
quasi-statically under gravity and a top-plate preload of ``seating_force``, without
breakage, until the unbalanced force ratio is below ``seating_tolerance`` and both
plates carry load, since a grain placed touching rests on one point that is not under
its centroid and a stack so placed comes apart sideways under load. The loading starts
from that state (``scene.info["seating"]``), and the top plate never strikes a free
grain. The single grain needs no seating: touching both plates it is at rest.

Every parameter is checked when a setup is made (a ValueError names it and its value),
and :meth:`~_Common.check_memory` refuses, before any grid is built, a resolution whose
grids would not fit in the machine's memory (:func:`available_memory`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import resource
from dataclasses import dataclass

import numpy as np

from ..particles import grains
from ..particles.frames import matrix_to_quat, quat_to_matrix, random_quat
from ..particles.particle import ImageParticle
from ..mechanics.scene import Material, Scene

__all__ = ["ThreeParticleSetup", "SingleSphereSetup", "place_on_top", "setup_from_dict", "convert_param",
           "available_memory", "BYTES_PER_GRID_VOXEL"]


def _number(name, value):
    if isinstance(value, bool) or value is None:
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None

log = logging.getLogger(__name__)


def _check_positive(name, value):
    v = _number(name, value)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be finite and positive, got {value!r}")
    return v


def _check_int(name, value, minimum):
    """A whole number >= ``minimum`` (an integral float is accepted); ValueError naming ``name`` otherwise."""
    ok = not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, np.integer, float, np.floating))
    if ok and isinstance(value, (float, np.floating)):
        ok = math.isfinite(value) and float(value).is_integer()
    if not ok:
        raise ValueError(f"{name} must be a whole number >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


def _check_bool(name, value):
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)) and value in (0, 1):
        return bool(value)
    raise ValueError(f"{name} must be true or false, got {value!r}")


# ---------------------------------------------------------------------------------------
# memory
# ---------------------------------------------------------------------------------------

#: Peak bytes per voxel of a grain's padded grid while it is built or broken
#: (``ImageParticle.from_mask``: 90, ``break_particle``: 96, measured with tracemalloc on
#: 48- and 72-voxel grains), and bytes per voxel it keeps (mask and field: 10).
BYTES_PER_GRID_VOXEL = {"transient": 100, "kept": 10}
#: Peak bytes per voxel (of diameter³) of the raster of an angular grain's mask (73 measured).
_MASK_RASTER_BYTES = 80


def _read_int(path):
    try:
        with open(path) as fh:
            text = fh.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def available_memory(*, proc="/proc", cgroup="/sys/fs/cgroup"):
    """Memory this process can still allocate, bytes, and where the bound comes from.

    The smallest of: ``MemAvailable`` of ``/proc/meminfo``; the cgroup's limit less its
    usage (cgroup v2 ``memory.max``/``memory.current``, or v1
    ``memory/memory.limit_in_bytes``/``memory.usage_in_bytes``) when a limit is set;
    the address-space limit (``ulimit -v``) less the process's ``VmSize``.

    Returns
    -------
    (bytes, str) or (None, str)
        None when nothing could be read (then no check is made).
    """
    found = []
    try:
        with open(os.path.join(proc, "meminfo")) as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    found.append((int(line.split()[1]) * 1024, "MemAvailable in /proc/meminfo"))
    except (OSError, ValueError, IndexError):
        pass
    for limit_f, usage_f, label in (("memory.max", "memory.current", "cgroup v2 memory.max"),
                                    ("memory/memory.limit_in_bytes", "memory/memory.usage_in_bytes",
                                     "cgroup v1 memory.limit_in_bytes")):
        limit = _read_int(os.path.join(cgroup, limit_f))
        if limit is not None and limit < 2**60:
            usage = _read_int(os.path.join(cgroup, usage_f)) or 0
            found.append((max(limit - usage, 0), f"the {label} of {limit / 1e9:.3g} GB less its usage"))
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        vm = 0
        try:
            with open(os.path.join(proc, "self", "status")) as fh:
                for line in fh:
                    if line.startswith("VmSize:"):
                        vm = int(line.split()[1]) * 1024
        except (OSError, ValueError, IndexError):
            pass
        found.append((max(soft - vm, 0), f"the address-space limit (ulimit -v) of {soft / 1e9:.3g} GB less "
                                         "what the process uses"))
    if not found:
        return None, "no memory information"
    return min(found)


@dataclass(frozen=True)
class _Common:
    """Parameters shared by the experiments (paper Table 1 defaults, SI units)."""

    strength: float = 100.0e6  # Pa: σ_B, strength of the original grains (Table 1; 45 MPa validates on Cil & Alshibli)
    density: float = 2650.0  # kg/m³: solid density of the grains
    kn: float = 7.0e6  # N/m: normal stiffness K of a node of the reference area (per_area) or of each node
    ks: float = 7.0e6  # N/m: shear stiffness of a node, the same way as kn
    mu: float = 0.4  # —: friction coefficient between grains
    walls_mu: float | None = None  # —: friction coefficient on the walls (none: the grains' mu), both engines
    stiffness: str = "per_area"  # —: per_area (the law does not depend on the node spacing) or per_node (the paper's)
    weibull_modulus: float = 3.0  # —: Weibull modulus m of the strengths and of their size effect (Eq. 16)
    dt: float = 1.0e-9  # s: the upper bound of the time step (dt_mode=adaptive) or the step (fixed)
    dt_mode: str = "adaptive"  # —: adaptive (lowered when the contacts need it) or fixed (refused above stable)
    dt_safety: float = 0.7  # —: the fraction of the critical step of the bodies in contact never exceeded
    damping: float = 0.5  # —: local damping (YADE's formula); 0.5 is quasi-static practice
    gravity: float = 9.81  # m/s²: gravitational acceleration, along -z
    top_velocity: float = 2.0  # m/s: speed of the top wall moving down
    target_displacement: float = 0.4e-3  # m: travel of the top wall at the end of the run
    grain_voxels: int = 48  # voxels: across a grain's volume-equivalent diameter (the image resolution)
    node_spacing: float = 31.25e-6  # m: surface-node spacing (the reference sampling); at least one voxel
    breakage: bool = True  # —: break grains (1) or only compress them (0)
    min_fragment_fraction: float = 0.005  # —: minimum fragment, a fraction of the original grain's volume
    min_fragment_size: float | None = None  # m: minimum fragment as a volume-equivalent diameter (none: the fraction)
    min_fragment_voxels: int = 64  # voxels: floor of the minimum fragment (smaller pieces are not resolved)
    resample_voxels: float | None = None  # voxels: re-sample fragments thinner than this across, finer (none: off)
    fines: str = "vanish"  # —: below the minimum fragment: vanish (booked as fines) or bodies (unbreakable load-carrying spheres; slower)
    random_strength: bool = False  # —: draw each original grain's σ_B from Weibull(strength (d/d0)^(-3/m), m)
    strength_seed: int = 0  # —: seed of those draws
    reference_diameter: float | None = None  # m: d_0, a grain of this size has σ_B = strength (none: the set-up's)
    check_interval: float | None = None  # s: simulated time between breakage checks (none: 2e-7 s, or check_every)
    output_interval: float | None = None  # s: simulated time between time-series rows (none: 1e-6 s)
    vtk_interval: float | None = None  # s: simulated time between VTK snapshots (none: 1e-5 s)
    check_every: int | None = None  # steps: the check interval in steps of dt, converted once (give one of the two)
    output_every: int | None = None  # steps: the row interval in steps of dt, converted once
    vtk_every: int | None = None  # steps: the VTK interval in steps of dt, converted once

    #: the intervals when neither ``*_interval`` nor ``*_every`` is given, s (the paper's
    #: 200, 1,000 and 10,000 steps of 1 ns)
    DEFAULT_INTERVALS = {"check": 2.0e-7, "output": 1.0e-6, "vtk": 1.0e-5}

    def _set(self, name, value):
        object.__setattr__(self, name, value)

    def __post_init__(self):
        for name in ("strength", "density", "kn", "ks", "weibull_modulus", "dt", "top_velocity", "target_displacement",
                     "node_spacing"):
            self._set(name, _check_positive(name, getattr(self, name)))
        for name in ("mu", "damping", "gravity"):
            v = _number(name, getattr(self, name))
            if not math.isfinite(v) or v < 0.0:
                raise ValueError(f"{name} must be finite and >= 0, got {getattr(self, name)!r}")
            self._set(name, v)
        if not 0.0 <= self.damping < 1.0:
            raise ValueError(f"damping must be in [0, 1), got {self.damping!r}")
        if self.walls_mu is not None:
            v = _number("walls_mu", self.walls_mu)
            if not math.isfinite(v) or v < 0.0:
                raise ValueError(f"walls_mu must be finite and >= 0 (or None: the grains' mu), got {self.walls_mu!r}")
            self._set("walls_mu", v)
        if self.stiffness not in ("per_area", "per_node"):
            raise ValueError(f"stiffness must be 'per_area' or 'per_node', got {self.stiffness!r}")
        if self.dt_mode not in ("adaptive", "fixed"):
            raise ValueError(f"dt_mode must be 'adaptive' or 'fixed', got {self.dt_mode!r}")
        v = _number("dt_safety", self.dt_safety)
        if not (math.isfinite(v) and 0.0 < v <= 1.0):
            raise ValueError(f"dt_safety must be in (0, 1], got {self.dt_safety!r}")
        self._set("dt_safety", v)
        self._set("grain_voxels", _check_int("grain_voxels", self.grain_voxels, 8))
        self._set("min_fragment_voxels", _check_int("min_fragment_voxels", self.min_fragment_voxels, 1))
        self._set("strength_seed", _check_int("strength_seed", self.strength_seed, 0))
        for kind in ("check", "output", "vtk"):
            every, interval = getattr(self, f"{kind}_every"), getattr(self, f"{kind}_interval")
            if every is not None and interval is not None:
                raise ValueError(f"give {kind}_interval (s) or {kind}_every (steps of dt), not both: got "
                                 f"{interval!r} and {every!r}")
            if every is not None:
                self._set(f"{kind}_every", _check_int(f"{kind}_every", every, 1))
            if interval is not None:
                self._set(f"{kind}_interval", _check_positive(f"{kind}_interval", interval))
        for name in ("breakage", "random_strength"):
            self._set(name, _check_bool(name, getattr(self, name)))
        f = _number("min_fragment_fraction", self.min_fragment_fraction)
        if not (math.isfinite(f) and 0.0 < f < 0.5):
            raise ValueError(f"min_fragment_fraction must be in (0, 0.5), got {self.min_fragment_fraction!r}")
        self._set("min_fragment_fraction", f)
        if self.min_fragment_size is not None:
            self._set("min_fragment_size", _check_positive("min_fragment_size", self.min_fragment_size))
            d = getattr(self, "diameter", getattr(self, "d50", None))
            if d is not None and self.min_fragment_size > d:
                raise ValueError(f"min_fragment_size must not exceed the grain size ({d:.4g} m), got "
                                 f"{self.min_fragment_size!r}")
        if self.fines not in ("bodies", "vanish"):
            raise ValueError(f"fines must be 'bodies' (unbreakable fine bodies) or 'vanish', got {self.fines!r}")
        if self.resample_voxels is not None:
            r = _check_positive("resample_voxels", self.resample_voxels)
            if not 1.0 <= r <= 64.0:
                raise ValueError(f"resample_voxels must be in [1, 64] voxels across (or None), got {self.resample_voxels!r}")
            self._set("resample_voxels", r)
        if self.reference_diameter is not None:
            from ..breakage.stress import check_reference_diameter

            self._set("reference_diameter", check_reference_diameter(self.reference_diameter))
        steps = self.target_displacement / (self.top_velocity * self.dt)
        if not steps < 2**62:
            raise ValueError(f"target_displacement / (top_velocity dt) = {steps:.3g} steps is too many to run")

    # ------------------------------------------------------------------ memory
    def _grid_voxels(self):
        """Estimated voxels of each grain's padded grid (mask + field padding of 5 voxels a side)."""
        raise NotImplementedError  # pragma: no cover (each setup says)

    def memory_estimate(self):
        """Peak memory of building and breaking the grains, bytes (an estimate on the high side).

        Measured peaks above the interpreter's own memory (build the three-particle scene,
        break one grain): 0.075 GB at ``grain_voxels`` 64 (estimate 0.099 GB), 0.41 GB
        at 128 (estimate 0.67 GB).

        Each grain keeps its mask and field (:data:`BYTES_PER_GRID_VOXEL` ``kept`` a
        voxel of its padded grid) and one grain at a time is built or broken
        (``transient``); angular grains are rasterised first.
        """
        grids = self._grid_voxels()
        b = BYTES_PER_GRID_VOXEL
        total = sum(grids) * b["kept"] + max(grids) * b["transient"]
        return int(total + self._raster_bytes())

    def _raster_bytes(self):
        return 0

    def check_memory(self, *, available=None):
        """Refuse (ValueError with the estimate and the limit) a resolution that would not fit in memory.

        ``available``: ``(bytes, source)`` as :func:`available_memory` gives (the default).
        """
        need = self.memory_estimate()
        have, source = available_memory() if available is None else available
        if have is not None and need > have:
            raise ValueError(
                f"grain_voxels = {self.grain_voxels} needs about {need / 1e9:.3g} GB to build and break the grains "
                f"({len(self._grid_voxels())} grids of up to {max(self._grid_voxels()):.3g} voxels), more than the "
                f"{have / 1e9:.3g} GB this process may still use ({source}); lower grain_voxels"
            )
        return need

    def interval(self, kind):
        """Simulated time between breakage checks (``"check"``), time-series rows (``"output"``) or
        VTK frames (``"vtk"``), s: ``<kind>_interval``, or ``<kind>_every`` steps of ``dt``
        converted once, or :attr:`DEFAULT_INTERVALS`. Intervals are in time (DESIGN.md §4), so
        that a change of ``dt`` changes nothing else.
        """
        if kind not in self.DEFAULT_INTERVALS:
            raise ValueError(f"kind must be one of {tuple(self.DEFAULT_INTERVALS)}, got {kind!r}")
        every, interval = getattr(self, f"{kind}_every"), getattr(self, f"{kind}_interval")
        if interval is not None:
            return float(interval)
        if every is not None:
            return int(every) * self.dt
        return float(self.DEFAULT_INTERVALS[kind])

    @property
    def n_steps(self):
        """Steps for the top wall to travel ``target_displacement`` at the step ``dt``."""
        return int(math.ceil(self.target_displacement / (self.top_velocity * self.dt)))

    #: d_0 when ``reference_diameter`` is None, m: the paper's grain size (its experiments'
    #: σ_B is that of a 0.75 mm grain); a pack overrides it with its d50.
    DEFAULT_REFERENCE_DIAMETER = 0.75e-3

    @property
    def d0(self):
        """d_0, m: ``reference_diameter``, or the set-up's own (:attr:`DEFAULT_REFERENCE_DIAMETER`)."""
        return float(self.DEFAULT_REFERENCE_DIAMETER if self.reference_diameter is None else self.reference_diameter)

    def initial_strengths(self, diameters):
        """(n,) σ_B of original grains of volume-equivalent ``diameters`` (m), Pa, size-hardened (docs/design.md §5).

        ``strength (d/d_0)^(−3/m)`` each, or, if ``random_strength``, Weibull draws of
        survival probability ``exp[−(d/d_0)³ (σ/strength)^m]`` (seed ``strength_seed``),
        with d_0 = :attr:`d0` and m = ``weibull_modulus``
        (:func:`idem_yade.breakage.stress.grain_strengths`).
        """
        from ..breakage.stress import grain_strengths

        return grain_strengths(self.strength, self.weibull_modulus, diameters, reference_diameter=self.d0,
                               random=self.random_strength, seed=self.strength_seed)

    def particle(self, mask, voxel_size):
        """An :class:`ImageParticle` of ``mask`` at ``voxel_size`` (m) with this set-up's density and node spacing.

        The node spacing is a length (``node_spacing``, m), so that refining the image does
        not change how finely the nodes sample a contact (docs/design.md §2); it is never finer
        than one voxel (the marching-cubes vertices are about a voxel apart), and that floor
        is logged when it binds.
        """
        spacing = max(float(self.node_spacing), float(voxel_size))
        if spacing > self.node_spacing:
            log.info("node spacing %.3g m is below one voxel (%.3g m): using one voxel", self.node_spacing, voxel_size)
        return ImageParticle.from_mask(mask, voxel_size, density=self.density, node_spacing=spacing)

    def material(self, reference_diameter):
        return Material(
            density=self.density,
            kn=self.kn,
            ks=self.ks,
            mu=self.mu,
            strength=self.strength,
            weibull_modulus=self.weibull_modulus,
            reference_diameter=reference_diameter,
            mu_wall=None if self.walls_mu is None else float(self.walls_mu),
            stiffness=self.stiffness,
        )

    def scene(self, reference_diameter):
        """An empty :class:`~idem_yade.mechanics.scene.Scene` with this set-up's material, gravity, time step and damping."""
        return Scene(
            material=self.material(reference_diameter),
            gravity=(0.0, 0.0, -self.gravity),
            dt=self.dt,
            damping=self.damping,
            dt_mode=self.dt_mode,
            dt_safety=self.dt_safety,
        )

    def to_dict(self):
        """Every parameter, JSON-friendly (for output attributes and captions)."""
        d = dataclasses.asdict(self)
        d["experiment"] = self.name
        d["n_steps"] = self.n_steps
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def place_on_top(lower, lower_pos, lower_rot, upper, upper_rot, xy, *, gap):
    """Lowest z of ``upper``'s centroid, above ``lower``, such that no node of either enters the other.

    Parameters
    ----------
    lower, upper : ImageParticle
    lower_pos : (3,) world position of ``lower``, m
    lower_rot, upper_rot : (3, 3) body → world rotations
    xy : (2,) world x, y of ``upper``'s centroid, m
    gap : float
        Clearance left between them, m (0: touching — the lowest height at which no node
        of either is inside the other, to a millionth of a voxel).

    Strategy: start from a separation where the bounding boxes cannot touch, then bisect
    on the height with a node-in-field test in both directions.
    """
    ln = lower_pos + lower.nodes @ lower_rot.T
    un = upper.nodes @ upper_rot.T  # relative to upper's centroid

    def clear(z):
        pos = np.array([xy[0], xy[1], z])
        d1, _ = lower.distance((pos + un - lower_pos) @ lower_rot)  # upper's nodes in lower
        d2, _ = upper.distance((ln - pos) @ upper_rot)  # lower's nodes in upper
        return d1.max() < -gap and d2.max() < -gap

    hi = ln[:, 2].max() - un[:, 2].min() + 2 * gap
    lo = lower_pos[2]
    if not clear(hi):  # cannot happen for a valid particle; guard anyway
        raise RuntimeError("could not find a clear height to place a grain")
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if clear(mid):
            hi = mid
        else:
            lo = mid
        if hi - lo < max(0.05 * gap, 1e-6 * min(lower.voxel_size, upper.voxel_size)):
            break
    return hi


@dataclass(frozen=True)
class ThreeParticleSetup(_Common):
    """Three angular grains under 1-D compression in a 1 × 1 × 2.5 mm box (paper Figs. 10–21)."""

    name: str = "three_particle"
    box: tuple = (1.0e-3, 1.0e-3, 2.5e-3)  # m: inner sides x, y, z of the box
    n_grains: int = 3  # —: number of grains stacked in the box
    diameter: float = 0.75e-3  # m: volume-equivalent diameter (the grains' mean)
    diameter_spread: float = 0.05  # —: relative spread of the grains' diameters
    angularity: float = 0.6  # —: angularity of the generated grains, 0 (rounded) to 1 (angular)
    elongation: float = 1.25  # —: elongation of the generated grains, longest / shortest axis (>= 1)
    grain_seed: int = 1  # —: seed of the grains' shapes
    orientation: str = "resting"  # —: initial orientations: resting, random or aligned (see orientations())
    orientation_seed: int = 0  # —: seed of the initial orientations
    seating: bool = True  # —: seat the stack under gravity and a preload before the loading (1) or not (0)
    seating_force: float = 0.02  # N: the top plate's preload while seating (20 kPa on the 1 mm² box)
    seating_tolerance: float = 0.01  # —: the unbalanced force ratio at which the seated grains are at rest

    def __post_init__(self):
        super().__post_init__()
        self._set("seating", _check_bool("seating", self.seating))
        self._set("seating_force", _check_positive("seating_force", self.seating_force))
        tol = _number("seating_tolerance", self.seating_tolerance)
        if not 0.0 < tol < 1.0:
            raise ValueError(f"seating_tolerance must be in (0, 1) (an unbalanced force ratio), got "
                             f"{self.seating_tolerance!r}")
        self._set("seating_tolerance", tol)
        try:
            box = tuple(self.box)
        except TypeError:
            raise ValueError(f"box must be three side lengths in m, got {self.box!r}") from None
        if len(box) != 3:
            raise ValueError(f"box must have three sides, got {self.box!r}")
        self._set("box", tuple(_check_positive("box side", s) for s in box))
        self._set("diameter", _check_positive("diameter", self.diameter))
        self._set("n_grains", _check_int("n_grains", self.n_grains, 1))
        spread = _number("diameter_spread", self.diameter_spread)
        if not 0.0 <= spread < 1.0:
            raise ValueError(f"diameter_spread must be in [0, 1) (the relative spread of the diameters), got "
                             f"{self.diameter_spread!r}")
        self._set("diameter_spread", spread)
        ang = _number("angularity", self.angularity)
        if not 0.0 <= ang <= 1.0:
            raise ValueError(f"angularity must be in [0, 1], got {self.angularity!r}")
        self._set("angularity", ang)
        el = _number("elongation", self.elongation)
        if not (math.isfinite(el) and el >= 1.0):
            raise ValueError(f"elongation must be finite and >= 1, got {self.elongation!r}")
        self._set("elongation", el)
        for name in ("grain_seed", "orientation_seed"):
            self._set(name, _check_int(name, getattr(self, name), 0))
        if self.orientation not in ("resting", "random", "aligned"):
            raise ValueError(f"orientation must be 'resting', 'random' or 'aligned', got {self.orientation!r}")

    def _grid_voxels(self):
        d = self.grain_voxels * (1.0 + self.diameter_spread)
        # measured: an angular grain's padded grid is 1.03-1.04 (d + 11)^3 at elongation 1.25
        return [1.2 * (d * (self.elongation / 1.25) ** (1.0 / 3.0) + 11.0) ** 3] * self.n_grains

    def _raster_bytes(self):
        d = self.grain_voxels * (1.0 + self.diameter_spread)
        return _MASK_RASTER_BYTES * d**3 * self.elongation / 1.25

    def grain_masks(self):
        """The grains' voxel masks and the common voxel size (m) (after :meth:`check_memory`)."""
        self.check_memory()
        h = self.diameter / self.grain_voxels
        rng = np.random.default_rng(self.grain_seed)
        spread = 1.0 + self.diameter_spread * (rng.random(self.n_grains) * 2.0 - 1.0)
        spread *= self.n_grains / spread.sum()  # mean diameter exactly as asked
        masks = [
            grains.angular_grain(
                self.grain_voxels * s,
                angularity=self.angularity,
                elongation=self.elongation,
                seed=int(self.grain_seed) * 1000 + k,
            )
            for k, s in enumerate(spread)
        ]
        return masks, h

    def orientations(self):
        """(n_grains, 3, 3) initial body → world rotations.

        - ``"resting"``: each grain lies on its flat side, as grains poured into a box
          come to rest: its shortest principal axis vertical, turned about the vertical by
          a random angle (``orientation_seed``);
        - ``"random"``: uniformly random orientations (``orientation_seed``);
        - ``"aligned"``: principal axes along the box axes, longest along x.
        """
        rng = np.random.default_rng(self.orientation_seed)
        if self.orientation == "aligned":
            return np.repeat(np.eye(3)[None], self.n_grains, axis=0)
        if self.orientation == "random":
            return quat_to_matrix(random_quat(rng, self.n_grains))
        # principal axes ascend in moment: axis 0 the longest, axis 2 the shortest (vertical)
        out = np.empty((self.n_grains, 3, 3))
        for k, a in enumerate(rng.uniform(0.0, 2.0 * math.pi, self.n_grains)):
            c, s = math.cos(a), math.sin(a)
            out[k] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            if rng.random() < 0.5:  # either face down
                out[k] = out[k] @ np.diag([1.0, -1.0, -1.0])
        return out

    def build(self, *, particles=None):
        """The scene: grains stacked bottom-up, touching, four side walls, bottom wall, moving top wall touching the
        stack; then seated (``seating``: :meth:`seat`).

        ``particles`` (optional list of ImageParticle) skips the mask → particle step.
        Raises ValueError when a grain does not fit the box in its orientation.
        """
        if particles is None:
            masks, h = self.grain_masks()
            particles = [_particle(m, h, self) for m in masks]
        h = particles[0].voxel_size
        scene = self.scene(self.d0)
        lx, ly, lz = self.box
        centre = np.array([0.5 * lx, 0.5 * ly])
        # at rest from the start (issue 28): each grain touches what holds it (the lowest
        # node on the bottom plate, the next grain on the one below), the top plate the
        # highest node; gravity's overlap on the plate is mg/k, below a picometre
        gap = 0.0
        rots = self.orientations()
        placed = []
        for k, (p, rot) in enumerate(zip(particles, rots)):
            world = p.nodes @ rot.T
            lo, hi = world.min(axis=0), world.max(axis=0)
            xy = centre - 0.5 * (lo[:2] + hi[:2])
            if np.any(xy + lo[:2] < 0.0) or np.any(xy + hi[:2] > np.array([lx, ly])):
                raise ValueError(
                    f"grain {k} is {(hi - lo)[0] * 1e3:.3f} × {(hi - lo)[1] * 1e3:.3f} mm across in its orientation "
                    f"and does not fit the {lx * 1e3:g} × {ly * 1e3:g} mm box; use another orientation_seed or smaller grains"
                )
            if not placed:
                z = gap - lo[2]
            else:
                q, qpos, qrot = placed[-1]
                z = place_on_top(q, qpos, qrot, p, rot, xy, gap=gap)
            pos = np.array([xy[0], xy[1], z])
            placed.append((p, pos, rot))
        top = max(pos[2] + (p.nodes @ rot.T)[:, 2].max() for p, pos, rot in placed) + gap
        if top > lz:
            raise ValueError(
                f"the stacked grains are {top * 1e3:.3f} mm high and do not fit the {lz * 1e3:g} mm box"
            )
        strengths = self.initial_strengths([p.equivalent_diameter for p, _, _ in placed])
        for k, (p, pos, rot) in enumerate(placed):
            scene.add_body(
                p, pos, matrix_to_quat(rot),
                meta={"parent": -1, "generation": 0, "original": k, "strength": float(strengths[k])},
            )
        # walls: normals point into the box; the top wall starts on the stack (≤ box height)
        scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), role="bottom")
        scene.add_wall((0.0, 0.0, top), (0.0, 0.0, -1.0), velocity=(0.0, 0.0, -self.top_velocity), role="top")
        scene.add_wall((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
        scene.add_wall((lx, 0.0, 0.0), (-1.0, 0.0, 0.0))
        scene.add_wall((0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
        scene.add_wall((0.0, ly, 0.0), (0.0, -1.0, 0.0))
        if self.seating:
            self.seat(scene)
        return scene

    def seat(self, scene):
        """Seat the stack of ``scene`` (:func:`~idem_yade.experiments.seating.seat_stack`, no breakage) and set the
        top wall moving down at ``top_velocity`` from where it rests; returns the
        :class:`~idem_yade.experiments.seating.SeatingReport` (also ``scene.info["seating"]``)."""
        from .seating import seat_stack

        report = seat_stack(scene, preload=self.seating_force, tolerance=self.seating_tolerance,
                            walls_mu=self.walls_mu)
        scene.walls[scene.top_wall].velocity = np.array([0.0, 0.0, -self.top_velocity])
        return report


@dataclass(frozen=True)
class SingleSphereSetup(_Common):
    """One sphere crushed between two plates (paper Figs. 8–9)."""

    name: str = "single_sphere"
    diameter: float = 0.75e-3  # m: volume-equivalent diameter of the sphere
    strength: float = 45.0e6  # Pa: σ_B of the sphere (the validation strength, 45 MPa)

    def __post_init__(self):
        super().__post_init__()
        self._set("diameter", _check_positive("diameter", self.diameter))

    def _grid_voxels(self):
        return [(self.grain_voxels + 12.0) ** 3]

    def build(self, *, particles=None):
        """The scene: the sphere resting on the bottom plate, the top plate on it, moving down."""
        h = self.diameter / self.grain_voxels
        if particles is None:
            self.check_memory()
            particles = [_particle(grains.sphere(self.grain_voxels), h, self)]
        (p,) = particles
        scene = self.scene(self.d0)
        lo, hi = p.nodes.min(axis=0), p.nodes.max(axis=0)
        # at rest from the start (issue 28): the lowest node on the bottom plate, the top
        # plate on the highest, no gap (gravity's overlap on the plate is mg/k, a picometre)
        pos = np.array([0.0, 0.0, -lo[2]])
        scene.add_body(p, pos, meta={"parent": -1, "generation": 0, "original": 0,
                                     "strength": float(self.initial_strengths([p.equivalent_diameter])[0])})
        scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), role="bottom")
        scene.add_wall((0.0, 0.0, pos[2] + hi[2]), (0.0, 0.0, -1.0), velocity=(0.0, 0.0, -self.top_velocity),
                       role="top")
        return scene


def _particle(mask, h, setup):
    """``setup.particle(mask, h)``; running out of memory says which parameter to lower."""
    try:
        return setup.particle(mask, h)
    except MemoryError as exc:
        raise MemoryError(f"out of memory building a grain of grain_voxels = {setup.grain_voxels} (estimated "
                          f"{setup.memory_estimate() / 1e9:.3g} GB in all); lower grain_voxels") from exc


_SETUPS = {"three_particle": ThreeParticleSetup, "three-particle": ThreeParticleSetup,
           "single_sphere": SingleSphereSetup, "single-sphere": SingleSphereSetup}


def setup_from_dict(name, params=None):
    """Build a setup by experiment name from a dict of parameters (CLI, yade-batch tables).

    Unknown parameter names raise ValueError listing the known ones; values are converted
    to the type of the default.
    """
    try:
        cls = _SETUPS[name]
    except KeyError:
        known = ", ".join(sorted({k.replace("_", "-") for k in _SETUPS}))
        raise ValueError(f"unknown experiment {name!r}; known: {known}") from None
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in (params or {}).items():
        key = key.replace("-", "_")
        if key not in fields or key == "name":
            raise ValueError(f"unknown parameter {key!r} for {name}; known: {', '.join(sorted(k for k in fields if k != 'name'))}")
        default = fields[key].default
        kwargs[key] = convert_param(key, value, default, kind=_FIELD_KINDS.get(key))
    return cls(**kwargs)


#: Setup fields whose None default does not say their type (for :func:`convert_param`).
_FIELD_KINDS = {"check_every": "int", "output_every": "int", "vtk_every": "int"}


def convert_param(key, value, default, *, kind=None):
    """A parameter given as text (command line, yade-batch table) in the type of its default.

    ``kind`` (``"int"``, ``"float"``, ``"bool"``, ``"str"``, ``"tuple"``) overrides the
    type taken from ``default``; a default of None takes a number (or "none"). Other
    values than text pass unchanged. ValueError names the parameter and the value:
    "none" for a parameter that cannot be None, NaN, inf or 1.5 for a whole number,
    text for a number.
    """
    if not isinstance(value, str):
        return value
    text = value.strip()
    if kind is None:
        kind = ("str" if isinstance(default, str) else "bool" if isinstance(default, bool)
                else "tuple" if isinstance(default, tuple) else "int" if isinstance(default, int)
                else "float")
    if kind == "str":
        return text  # text stays text ("none" is a word, e.g. the shape option)
    if text.lower() in ("none", "null"):
        if default is None:
            return None
        raise ValueError(f"{key} cannot be none; it takes {'a whole number' if kind == 'int' else 'a value'} "
                         f"(default {default!r}), got {value!r}")
    if kind == "bool":
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{key} must be true/false (1/0), got {value!r}")
    if kind == "tuple":
        try:
            return tuple(float(t) for t in text.replace(",", " ").split())
        except ValueError:
            raise ValueError(f"{key} must be numbers separated by spaces or commas, got {value!r}") from None
    try:
        x = float(text)
    except ValueError:
        raise ValueError(f"{key} must be a {'whole number' if kind == 'int' else 'number'}, got {value!r}") from None
    if kind == "int":
        if not (math.isfinite(x) and x.is_integer()):
            raise ValueError(f"{key} must be a whole number, got {value!r}")
        try:
            return int(text)
        except ValueError:
            return int(x)  # e.g. "1e6"
    return x
