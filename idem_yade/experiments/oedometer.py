"""The oedometer: 1-D compression of a crushable pack, from a grading or from a labelled CT image (docs/design.md §6).

Contract: :class:`OedometerSetup` is a frozen dataclass of physical parameters in SI units
(Table 1 defaults for the material) that builds a packed
:class:`~idem_yade.mechanics.scene.Scene` — the grains at rest in a rigid box of four side
walls (the oedometer's ring), a base named ``bottom`` and a loading wall named ``top``
resting on the grains under a small seating stress — and describes the loading as a
sequence of :class:`Stage` (strain control: the top wall at a constant speed; stress
control: a servo to a target vertical stress; unloading). The loading itself runs in
:mod:`idem_yade.experiments.loading` over either host. Nothing here integrates the loading.

The grains come from one of three sources (``source``):

- ``"grading"``: ``n_grains`` seeded angular grains (:func:`~idem_yade.particles.grains.angular_grain`)
  whose sizes follow a grading in metres — a log-normal one of median ``d50`` and
  uniformity ``C_u = d60/d10`` (``uniformity``), or a sieve analysis (``sieve_sizes``,
  ``sieve_passing``) — on one voxel size ``d50 / grain_voxels`` (one scan resolution);
- ``"copies"``: ``n_grains`` copies of one grain image (``grain_image``, voxel size
  ``image_voxel_size``), each turned at random;
- ``"image"``: a labelled 3-D image (``labels``: .npy/.tif/.h5, 0 = pores, one label per
  grain; voxel size ``image_voxel_size``), each grain where it was imaged
  (:func:`~idem_yade.particles.labels.particles_from_labels`).

The first two are packed without overlaps to the target ``porosity`` by radius expansion
from a loose lattice (:func:`~idem_yade.experiments.packing.pack_box`); imaged grains are
settled in place under the seating stress (:func:`~idem_yade.experiments.packing.settle_box`).
Overlapping imaged grains are refused, as in every engine start (``label_erode`` separates
touching labels by eroding them a voxel).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..mechanics.scene import Scene
from ..particles import grains
from ..particles.frames import matrix_to_quat, quat_to_matrix, random_quat
from ..particles.labels import particles_from_labels
from ..particles.particle import ImageParticle
from . import packing
from .setups import _SETUPS, _check_positive, _Common

__all__ = ["OedometerSetup", "Stage", "grading_sizes", "synthetic_labels", "save_pack", "load_pack"]

log = logging.getLogger(__name__)

#: the smallest grain the generator makes, in voxels across (a resolvability floor)
MIN_GRAIN_VOXELS = 8


@dataclass(frozen=True)
class Stage:
    """One stage of an oedometer's loading.

    Attributes
    ----------
    kind : {"strain", "stress"}
        ``"strain"``: the top wall moves at ``velocity``; ``"stress"``: it is servo-controlled
        to the vertical stress ``stress``.
    velocity : float
        Strain stages: the top wall's speed into the sample, m/s (negative: unloading,
        the wall moves away).
    until_strain : float or None
        A compression stage ends at this axial strain.
    until_stress : float or None
        An unloading stage ends when the vertical stress falls to this, Pa.
    stress : float or None
        Stress stages: the target vertical stress, Pa.
    max_speed : float
        Stress stages: the largest speed of the servo-controlled wall, m/s.
    tolerance : float
        Stress stages end when the stress is within this fraction of the target on three
        output rows in a row.
    max_steps : int
        Every stage ends after this many steps at most.
    label : str
        Name for outputs and plots (``"compression"``, ``"unloading"``, ``"1 MPa"``...).
    """

    kind: str
    velocity: float = 0.0
    until_strain: float | None = None
    until_stress: float | None = None
    stress: float | None = None
    max_speed: float = 0.0
    tolerance: float = 0.02
    max_steps: int = 10**9
    label: str = ""

    def __post_init__(self):
        if self.kind not in ("strain", "stress"):
            raise ValueError(f"Stage.kind must be 'strain' or 'stress', got {self.kind!r}")
        if self.kind == "strain":
            if not (math.isfinite(self.velocity) and self.velocity != 0.0):
                raise ValueError(f"a strain stage needs a non-zero finite velocity, got {self.velocity!r}")
            if self.velocity > 0.0 and self.until_strain is None:
                raise ValueError("a compression stage needs until_strain")
            if self.velocity < 0.0 and self.until_stress is None:
                raise ValueError("an unloading stage needs until_stress")
        else:
            if self.stress is None or not (math.isfinite(self.stress) and self.stress > 0.0):
                raise ValueError(f"a stress stage needs a target stress > 0 Pa, got {self.stress!r}")
            if not (math.isfinite(self.max_speed) and self.max_speed > 0.0):
                raise ValueError(f"a stress stage needs max_speed > 0 m/s, got {self.max_speed!r}")
        if int(self.max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps!r}")


def grading_sizes(n, *, d50=None, uniformity=None, sieve_sizes=(), sieve_passing=()):
    """``n`` diameters (m) whose mass grading follows a target grading.

    The target is either a log-normal mass distribution given by its median ``d50`` (m)
    and its uniformity coefficient ``C_u = d60 / d10`` (>= 1; 1 gives one size), or a
    sieve analysis: ``sieve_sizes`` (m, increasing) with the percentages by mass passing
    each (``sieve_passing``, 0–100, non-decreasing, 100 at the largest), read log-linearly
    between sieves.

    Strategy: the mass distribution is turned into a number distribution (``dN ∝ dM / d³``)
    on a fine logarithmic grid and the ``n`` sizes are its quantiles at ``(k + ½) / n``:
    deterministic (no sampling noise) and, for n of a few tens, the mass grading of the
    ``n`` grains is within a few percent of the target.

    Returns
    -------
    (n,) float
        Diameters, increasing, m.
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n!r}")
    sizes = np.asarray(sieve_sizes, dtype=np.float64).reshape(-1)
    passing = np.asarray(sieve_passing, dtype=np.float64).reshape(-1)
    if sizes.size or passing.size:
        if sizes.size != passing.size or sizes.size < 2:
            raise ValueError(f"sieve_sizes and sieve_passing must have the same length >= 2, got {sizes.size} "
                             f"and {passing.size}")
        if np.any(~np.isfinite(sizes)) or np.any(sizes <= 0.0) or np.any(np.diff(sizes) <= 0.0):
            raise ValueError(f"sieve_sizes must be positive and increasing (m), got {sizes.tolist()}")
        if np.any(np.diff(passing) < 0.0) or passing[0] < 0.0 or abs(passing[-1] - 100.0) > 1e-9:
            raise ValueError(f"sieve_passing must rise from >= 0 to 100 (percent by mass), got {passing.tolist()}")
        logd = np.linspace(math.log(sizes[0]), math.log(sizes[-1]), 4001)
        cdf_m = np.interp(logd, np.log(sizes), passing / 100.0)
        if passing[0] > 0.0:
            # mass below the smallest sieve: lumped at its size
            cdf_m[0] = passing[0] / 100.0
    else:
        if d50 is None or uniformity is None:
            raise ValueError("give d50 and uniformity, or sieve_sizes and sieve_passing")
        d50 = _check_positive("d50", d50)
        cu = float(uniformity)
        if not (math.isfinite(cu) and cu >= 1.0):
            raise ValueError(f"uniformity (d60/d10) must be finite and >= 1, got {uniformity!r}")
        if cu == 1.0:
            return np.full(n, d50)
        # log-normal by mass: ln d60 - ln d10 = σ (z(0.6) - z(0.1))
        sigma = math.log(cu) / (0.2533471031357997 + 1.2815515655446004)
        mu = math.log(d50)
        logd = np.linspace(mu - 4.0 * sigma, mu + 4.0 * sigma, 4001)
        from scipy.special import ndtr

        cdf_m = ndtr((logd - mu) / sigma)
    dm = np.diff(cdf_m, prepend=0.0)
    dn = dm / np.exp(3.0 * logd)
    cdf_n = np.cumsum(dn)
    cdf_n /= cdf_n[-1]
    q = (np.arange(n) + 0.5) / n
    return np.exp(np.interp(q, cdf_n, logd))


def synthetic_labels(n_per_side=2, *, grain_voxels=16, gap_voxels=2, seed=0, angularity=0.6, elongation=1.25):
    """A small labelled image of angular grains, for trying the CT-image path (and the tests).

    ``n_per_side³`` grains of about ``grain_voxels`` voxels across, each at a jittered
    lattice place, turned at random, at least ``gap_voxels`` apart (so the labels do not
    touch); 0 = pores, 1..K = grains. Returns an int32 array (axis 0 = x, 2 = z).
    """
    from scipy import ndimage

    k = int(n_per_side)
    if k < 1:
        raise ValueError(f"n_per_side must be >= 1, got {n_per_side!r}")
    rng = np.random.default_rng(seed)
    masks = []
    for i in range(k ** 3):
        m = grains.angular_grain(grain_voxels, angularity=angularity, elongation=elongation, seed=int(seed) * 1000 + i)
        r = quat_to_matrix(random_quat(rng))
        # rotate the mask about its centre (nearest neighbour, a voxel image)
        c = (np.array(m.shape) - 1) / 2.0
        size = int(np.ceil(np.linalg.norm(m.shape))) + 2
        out_c = (size - 1) / 2.0
        offset = c - r.T @ np.full(3, out_c)
        rot = ndimage.affine_transform(m.astype(np.uint8), r.T, offset=offset, output_shape=(size,) * 3, order=0)
        nz = np.nonzero(rot)
        rot = rot[nz[0].min():nz[0].max() + 1, nz[1].min():nz[1].max() + 1, nz[2].min():nz[2].max() + 1].astype(bool)
        masks.append(rot)
    cell = max(max(m.shape) for m in masks) + int(gap_voxels)
    image = np.zeros((k * cell + gap_voxels,) * 3, dtype=np.int32)
    for i, m in enumerate(masks):
        ijk = np.array(np.unravel_index(i, (k, k, k)))
        free = cell - int(gap_voxels) - np.array(m.shape)
        lo = gap_voxels + ijk * cell + rng.integers(0, free + 1)
        region = image[lo[0]:lo[0] + m.shape[0], lo[1]:lo[1] + m.shape[1], lo[2]:lo[2] + m.shape[2]]
        region[m] = i + 1
    return image


@dataclass(frozen=True)
class OedometerSetup(_Common):
    """1-D compression of a crushable pack in a rigid box (see the module docstring).

    Size parameters are in metres, stresses in Pa, speeds in m/s; ``grain_voxels`` is
    the resolution (voxels across a grain of size ``d50``), ``top_velocity`` the speed of
    the top wall under strain control.
    """

    name: str = "oedometer"
    source: str = "grading"  # —: where the grains come from: grading, copies or image
    n_grains: int = 125  # —: number of grains (grading, copies)
    d50: float = 0.75e-3  # m: median grain size by mass
    uniformity: float = 1.5  # —: C_u = d60 / d10 of the log-normal grading
    sieve_sizes: tuple = ()  # m: sieve sizes, increasing (overrides d50 and uniformity)
    sieve_passing: tuple = ()  # %: percentage by mass passing each sieve
    angularity: float = 0.6  # —: angularity of the generated grains, 0 (rounded) to 1 (angular)
    elongation: float = 1.25  # —: elongation of the generated grains, longest / shortest axis (>= 1)
    grain_seed: int = 1  # —: seed of the grains' shapes and sizes
    orientation_seed: int = 0  # —: seed of the grains' orientations and of the packing
    grain_voxels: int = 20  # voxels: across a grain of size d50
    node_spacing: float = 75.0e-6  # m: surface-node spacing: 2 voxels at d50 / 20, about 400 nodes a grain
    grain_image: str = ""  # path: one grain image (.npy/.tif/.h5) for source=copies
    labels: str = ""  # path: labelled image (.npy/.tif/.h5; 0 = pores) for source=image
    label_dataset: str = ""  # —: its HDF5 dataset, if the file holds several
    label_erode: int = 0  # voxels: erosion of each label (separates touching labels)
    image_voxel_size: float = 0.0  # m: voxel size of grain_image / labels
    porosity: float = 0.42  # —: target porosity of the packing
    porosity_tolerance: float = 0.01  # —: the packing lowers its friction until within this of the target porosity
    box_width: float = 0.0  # m: side of the square section; 0: from the aspect ratio
    aspect: float = 1.0  # —: height / width of the packed sample when box_width is 0
    packing_friction: float = 0.2  # —: friction at the start of the packing (lowered to reach the porosity)
    packing_stiffness: float = 0.01  # —: node stiffness of the packing, a fraction of kn
    packing_damping: float = 0.7  # —: local damping during the packing
    growth_speed: float = 0.5  # m/s: surface growth speed of the radius expansion
    seating_stress: float = 20.0e3  # Pa: the top wall's stress at the end of the packing
    seating_speed: float = 0.5  # m/s: the most a wall moves at while seating
    pack_file: str = ""  # path: .h5 packed sample: loaded if it exists, else packed and saved to it
    loading: str = "strain"  # —: strain or stress control
    target_strain: float = 0.05  # —: strain control: axial strain at the end of the compression
    unload: bool = False  # —: strain control: then move the top wall back until unload_stress
    unload_stress: float = 20.0e3  # Pa: strain control: the stress at which the unloading ends
    stress_stages: tuple = (0.5e6, 1.0e6, 2.0e6, 4.0e6, 8.0e6, 2.0e6, 0.5e6)  # Pa: stress control: stage targets
    stage_tolerance: float = 0.02  # —: stress control: relative tolerance on each target
    stage_steps: int = 400_000  # steps: stress control: the most per stage
    random_strength: bool = True  # —: Weibull strengths (scale strength, modulus weibull_modulus)
    record_shapes: bool = False  # —: shape descriptors of every new grain in the outputs (slow with many fragments)
    #: the paper's cadence of an oedometer: 500, 1,000 and 20,000 steps of 1 ns
    DEFAULT_INTERVALS = {"check": 5.0e-7, "output": 1.0e-6, "vtk": 2.0e-5}

    def __post_init__(self):
        super().__post_init__()
        if self.source not in ("grading", "copies", "image"):
            raise ValueError(f"source must be 'grading', 'copies' or 'image', got {self.source!r}")
        if self.loading not in ("strain", "stress"):
            raise ValueError(f"loading must be 'strain' or 'stress', got {self.loading!r}")
        if int(self.n_grains) < 1:
            raise ValueError(f"n_grains must be >= 1, got {self.n_grains!r}")
        for name in ("d50", "uniformity", "aspect", "packing_stiffness", "growth_speed", "seating_stress",
                     "target_strain", "unload_stress", "stage_tolerance", "porosity_tolerance", "seating_speed"):
            _check_positive(name, getattr(self, name))
        if self.uniformity < 1.0:
            raise ValueError(f"uniformity (d60/d10) must be >= 1, got {self.uniformity!r}")
        if not 0.0 < self.porosity < 1.0:
            raise ValueError(f"porosity must be in (0, 1), got {self.porosity!r}")
        if not 0.0 < self.target_strain < 1.0:
            raise ValueError(f"target_strain must be in (0, 1), got {self.target_strain!r}")
        if self.box_width < 0.0 or not math.isfinite(self.box_width):
            raise ValueError(f"box_width must be >= 0 m (0: from the aspect ratio), got {self.box_width!r}")
        if not (0.0 <= self.packing_friction and math.isfinite(self.packing_friction)):
            raise ValueError(f"packing_friction must be finite and >= 0, got {self.packing_friction!r}")
        if not 0.0 <= self.packing_damping < 1.0:
            raise ValueError(f"packing_damping must be in [0, 1), got {self.packing_damping!r}")
        if self.source in ("copies", "image"):
            path = self.grain_image if self.source == "copies" else self.labels
            what = "grain_image" if self.source == "copies" else "labels"
            if not path:
                raise ValueError(f"source={self.source!r} needs {what} (a path to the image)")
            if not (math.isfinite(self.image_voxel_size) and self.image_voxel_size > 0.0):
                raise ValueError(f"source={self.source!r} needs image_voxel_size > 0 (m), got {self.image_voxel_size!r}")
        if self.loading == "stress":
            st = tuple(float(v) for v in self.stress_stages)
            if not st or any(not (math.isfinite(v) and v > 0.0) for v in st):
                raise ValueError(f"stress_stages must be stresses > 0 Pa, got {self.stress_stages!r}")
        if int(self.stage_steps) < 1:
            raise ValueError(f"stage_steps must be >= 1, got {self.stage_steps!r}")
        if int(self.label_erode) < 0:
            raise ValueError(f"label_erode must be >= 0 voxels, got {self.label_erode!r}")

    # ------------------------------------------------------------------ sizes
    @property
    def d0(self):
        """d_0, m: ``reference_diameter``, or the pack's ``d50`` (the σ_B asked is that of a d50 grain)."""
        return float(self.d50 if self.reference_diameter is None else self.reference_diameter)

    @property
    def voxel_size(self):
        """Voxel edge of the grains, m (``d50 / grain_voxels``, or the image's)."""
        return self.image_voxel_size if self.source != "grading" else self.d50 / self.grain_voxels

    def grain_sizes(self):
        """(n_grains,) diameters of the graded grains, m, shuffled by ``grain_seed``."""
        d = grading_sizes(self.n_grains, d50=self.d50, uniformity=self.uniformity, sieve_sizes=self.sieve_sizes,
                          sieve_passing=self.sieve_passing)
        return np.random.default_rng(self.grain_seed).permutation(d)

    @property
    def n_steps(self):
        """Steps of the strain-controlled compression of a sample of the estimated height (the
        packing sets the real one); stress control: ``stage_steps`` per stage at most."""
        if self.loading == "stress":
            return int(self.stage_steps) * len(self.stress_stages)
        n = 1.0 - self.porosity
        d = grading_sizes(self.n_grains, d50=self.d50, uniformity=self.uniformity, sieve_sizes=self.sieve_sizes,
                          sieve_passing=self.sieve_passing) if self.source == "grading" else np.full(self.n_grains, self.d50)
        v_s = float(np.sum(math.pi / 6.0 * d**3))
        h = (v_s / n * self.aspect**2) ** (1.0 / 3.0)
        steps = self.target_strain * h / (self.top_velocity * self.dt)
        return int(math.ceil(steps * (2.0 if self.unload else 1.0)))

    def _grid_voxels(self):
        """Estimated voxels of each grain's padded grid (for :meth:`check_memory`)."""
        if self.source == "grading":
            d = self.grain_sizes() / self.voxel_size
            return [1.2 * (v * (self.elongation / 1.25) ** (1.0 / 3.0) + 11.0) ** 3 for v in d]
        if self.source == "copies":
            shape = np.array(grains.load_mask(self.grain_image).shape, dtype=float)
            return [float(np.prod(shape + 11.0))] * int(self.n_grains)
        lab = _read_labels(self)
        counts = np.bincount(lab.ravel())[1:]
        return [1.2 * (np.cbrt(c) * 1.3 + 11.0) ** 3 for c in counts[counts > 0]]

    # ------------------------------------------------------------------ stages
    def stages(self):
        """The loading as a tuple of :class:`Stage`.

        Strain control: one compression at ``top_velocity`` to ``target_strain`` (and, with
        ``unload``, the way back at the same speed until the stress is ``unload_stress``).
        Stress control: one servo stage per ``stress_stages`` value, the top wall at most at
        ``top_velocity``; values below an earlier one are unloading.
        """
        if self.loading == "strain":
            out = [Stage("strain", velocity=self.top_velocity, until_strain=self.target_strain, label="compression")]
            if self.unload:
                out.append(Stage("strain", velocity=-self.top_velocity, until_stress=self.unload_stress,
                                 label="unloading"))
            return tuple(out)
        out = []
        peak = 0.0
        for s in self.stress_stages:
            s = float(s)
            kind = "unloading" if s < peak else "loading"
            peak = max(peak, s)
            out.append(Stage("stress", stress=s, max_speed=self.top_velocity, tolerance=self.stage_tolerance,
                             max_steps=int(self.stage_steps), label=f"{kind} {s / 1e6:g} MPa"))
        return tuple(out)

    # ------------------------------------------------------------------ grains
    def initial_grains(self):
        """The grains before packing: ``(particles, rotations (N, 3, 3), metas)``.

        Graded grains are built on the voxel size ``d50 / grain_voxels``; a grain smaller
        than ``MIN_GRAIN_VOXELS`` voxels across is refused (ValueError naming its size).
        """
        rng = np.random.default_rng(self.orientation_seed)
        n = int(self.n_grains)
        if self.source == "copies":
            mask = grains.load_mask(self.grain_image)
            from ..particles.particle import as_binary_mask

            p = self.particle(as_binary_mask(mask, largest_component=True), self.image_voxel_size)
            particles = [p] * n
        else:
            h = self.voxel_size
            sizes = self.grain_sizes()
            small = float(sizes.min()) / h
            if small < MIN_GRAIN_VOXELS:
                raise ValueError(
                    f"the smallest grain of the grading ({sizes.min() * 1e3:.4g} mm) is {small:.1f} voxels across "
                    f"at the voxel size {h * 1e6:.3g} µm (d50 / grain_voxels); it needs at least {MIN_GRAIN_VOXELS}: "
                    "raise grain_voxels or narrow the grading")
            particles = []
            for k, d in enumerate(sizes):
                m = grains.angular_grain(d / h, angularity=self.angularity, elongation=self.elongation,
                                         seed=int(self.grain_seed) * 100003 + k)
                particles.append(self.particle(m, h))
        rotations = quat_to_matrix(random_quat(rng, n)).reshape(n, 3, 3)
        strengths = self.initial_strengths([p.equivalent_diameter for p in particles])
        metas = [{"parent": -1, "generation": 0, "original": k, "strength": float(strengths[k])} for k in range(n)]
        return particles, rotations, metas

    def box_section(self, particles):
        """``(lx, ly)`` of the packing box, m: ``box_width`` square, or the width that gives
        the sample ``aspect`` = height / width at the target porosity."""
        if self.box_width > 0.0:
            return self.box_width, self.box_width
        v_s = float(sum(p.volume for p in particles))
        w = (v_s / ((1.0 - self.porosity) * self.aspect)) ** (1.0 / 3.0)
        return w, w

    # ------------------------------------------------------------------ scene
    def build(self, *, particles=None, progress=None):
        """The packed sample: a :class:`Scene` of grains at rest in the box (``scene.info["packing"]``).

        With ``pack_file`` set, an existing file is loaded instead of packing (and a new
        pack is saved to it). ``progress``: where the packing of graded grains keeps its
        progress as it goes (:func:`~idem_yade.experiments.packing.pack_box`'s
        ``checkpoint``; the runs give it a
        :class:`~idem_yade.results.checkpoint.ProgressFile` at :meth:`packing_checkpoint`),
        so that a packing interrupted (Ctrl-C, a crash) resumes from there when built
        again with the same parameters. ``particles`` (a list of ImageParticle) replaces the
        generated grains of a grading.
        """
        if self.pack_file and Path(self.pack_file).is_file():
            scene = load_pack(self.pack_file, self)
            log.info("loaded the packed sample from %s", self.pack_file)
            return scene
        if self.source == "image":
            scene = self._image_scene()
            packing.settle_box(scene, seating_stress=self.seating_stress, seating_speed=self.seating_speed,
                               walls_mu=self.walls_mu)
        else:
            ps, rots, metas = self.initial_grains()
            if particles is not None:
                ps = list(particles)
                if len(ps) != len(rots):
                    raise ValueError(f"{len(ps)} particles given for n_grains = {self.n_grains}")
            scene, _ = packing.pack_box(
                ps, rots, box=self.box_section(ps), porosity=self.porosity, material=self.material(self.d0),
                gravity=self.gravity, dt=self.dt, damping=self.damping, dt_mode=self.dt_mode, dt_safety=self.dt_safety,
                seed=self.orientation_seed,
                packing_stiffness=self.packing_stiffness, packing_friction=self.packing_friction,
                packing_damping=self.packing_damping, growth_speed=self.growth_speed,
                seating_stress=self.seating_stress, seating_speed=self.seating_speed, walls_mu=self.walls_mu,
                porosity_tolerance=self.porosity_tolerance,
                metas=metas, checkpoint=progress)
        if self.pack_file:
            save_pack(self.pack_file, scene)
        return scene

    def packing_checkpoint(self):
        """Where the runs keep the packing's progress: ``<pack_file>.partial.h5`` (None without ``pack_file``)."""
        return f"{self.pack_file}.partial.h5" if self.pack_file else None

    def _image_scene(self):
        placed = particles_from_labels(self.labels if not self.label_dataset else _read_labels(self),
                                       self.image_voxel_size, density=self.density, erode=int(self.label_erode),
                                       node_spacing=max(float(self.node_spacing), self.image_voxel_size))
        h = self.image_voxel_size
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for g in placed:
            w = g.pos + g.particle.nodes @ g.rotation.T
            lo = np.minimum(lo, w.min(axis=0))
            hi = np.maximum(hi, w.max(axis=0))
        gap = 0.5 * h
        shift = gap - lo  # the box from the origin; the grains keep their imaged places relative to each other
        lx, ly, lz = hi - lo + 2.0 * gap
        scene = self.scene(self.d0)
        strengths = self.initial_strengths([g.particle.equivalent_diameter for g in placed])
        for k, g in enumerate(placed):
            scene.add_body(g.particle, g.pos + shift, matrix_to_quat(g.rotation),
                           meta={"parent": -1, "generation": 0, "original": k, "label": int(g.label),
                                 "strength": float(strengths[k])})
        packing._box_walls(scene, lx, ly, lz)
        return scene

    def to_dict(self):
        d = super().to_dict()
        d["stages"] = [dataclasses.asdict(s) for s in self.stages()]
        return d


def _read_labels(setup):
    from ..particles.labels import load_labels

    return load_labels(setup.labels, dataset=setup.label_dataset or None)


# ---------------------------------------------------------------------------------------
# pack files: a packed sample, to load it again instead of packing
# ---------------------------------------------------------------------------------------

def save_pack(path, scene):
    """Write a packed sample (grain images, voxel sizes, placements, metadata, walls, packing report) to HDF5.

    :func:`load_pack` rebuilds the same scene from it: the particles are rebuilt from their
    voxel masks (the same masks give the same fields, nodes and frames).
    """
    import json

    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = "idem_yade.pack"
        rep = scene.info.get("packing")
        f.attrs["packing"] = json.dumps(rep.as_dict() if rep is not None else {})
        g = f.create_group("grains")
        for k, (i, b) in enumerate(sorted(scene.bodies.items())):
            p = b.particle
            d = g.create_dataset(f"{k:06d}", data=p.mask.astype(np.uint8), compression="gzip")
            d.attrs["id"] = i
            d.attrs["voxel_size"] = p.voxel_size
            d.attrs["density"] = p.density
            d.attrs["smoothing"] = p.smoothing
            d.attrs["node_spacing"] = p.node_spacing
            d.attrs["field_origin"] = p.field_origin
            d.attrs["pos"] = b.pos
            d.attrs["quat"] = b.quat
            d.attrs["meta"] = json.dumps(b.meta)
        w = f.create_group("walls")
        ids = sorted(scene.walls)
        w["id"] = np.array(ids, dtype=np.int64)
        w["point"] = np.array([scene.walls[i].point for i in ids])
        w["normal"] = np.array([scene.walls[i].normal for i in ids])
        w.attrs["top"] = -1 if scene.top_wall is None else scene.top_wall
        w.attrs["bottom"] = -1 if scene.bottom_wall is None else scene.bottom_wall
    tmp.replace(path)
    return path


def load_pack(path, setup):
    """The scene of a pack file written by :func:`save_pack`, with ``setup``'s material, gravity, time step and damping."""
    import json

    import h5py

    from .packing import PackingReport

    scene = setup.scene(setup.d0)
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != "idem_yade.pack":
            raise ValueError(f"{path} is not a pack file (format {f.attrs.get('format')!r})")
        items = []
        for name in sorted(f["grains"]):
            d = f["grains"][name]
            mask = d[()].astype(bool)
            h = float(d.attrs["voxel_size"])
            # the stored mask is the particle's padded one: its index (0, 0, 0) sits at field_origin
            p = ImageParticle.from_mask(mask, h, density=float(d.attrs["density"]), smoothing=float(d.attrs["smoothing"]),
                                        node_spacing=float(d.attrs["node_spacing"]),
                                        origin=np.asarray(d.attrs["field_origin"]))
            items.append((int(d.attrs["id"]), p, np.asarray(d.attrs["pos"]), np.asarray(d.attrs["quat"]),
                          json.loads(d.attrs["meta"])))
        walls = f["walls"]
        wall_rows = list(zip(walls["id"][()].tolist(), walls["point"][()], walls["normal"][()]))
        top, bottom = int(walls.attrs["top"]), int(walls.attrs["bottom"])
        rep = json.loads(f.attrs["packing"])
    # σ_B from this set-up (size-hardened, docs/design.md §5), not from whoever wrote the file
    originals = sorted((it for it in items if it[4].get("generation", 0) == 0), key=lambda it: it[4].get("original", 0))
    for it, s in zip(originals, setup.initial_strengths([it[1].equivalent_diameter for it in originals])):
        it[4]["strength"] = float(s)
    for sid in sorted([i for i, *_ in items] + [i for i, *_ in wall_rows]):
        hit = [it for it in items if it[0] == sid]
        if hit:
            _, p, pos, quat, meta = hit[0]
            scene.add_body(p, pos, quat, id=sid, meta=meta)
        else:
            _, point, normal = [w for w in wall_rows if w[0] == sid][0]
            scene.add_wall(point, normal, id=sid)
    scene.set_loading_walls(top=top if top >= 0 else None, bottom=bottom if bottom >= 0 else None)
    if rep:
        scene.info["packing"] = PackingReport(**rep)
    return scene


_SETUPS["oedometer"] = OedometerSetup
