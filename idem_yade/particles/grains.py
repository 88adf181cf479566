"""Grain masks: every function returns (or stores) a 3-D boolean voxel mask, True inside the grain.

Generators build masks in voxel units (a grain is ``diameter_vox`` voxels across); loaders
read segmented images from ``.npy``, ``.tif``/``.tiff`` and ``.h5``/``.hdf5`` files. Array
axis ``a`` of a mask is grid axis ``a`` of docs/design.md §3: index ``(i, j, k)`` is the voxel
whose centre is at ``origin + voxel_size * (i, j, k)``; the physical voxel size is given
later, when a mask becomes a particle.
"""

from __future__ import annotations

import logging
import math
import numbers
import os
from pathlib import Path

import numpy as np
from scipy import ndimage

__all__ = [
    "require_mask",
    "sphere",
    "ellipsoid",
    "angular_grain",
    "load_mask",
    "save_mask",
    "MASK_SUFFIXES",
]

logger = logging.getLogger(__name__)

#: File suffixes understood by :func:`load_mask` and :func:`save_mask`.
MASK_SUFFIXES = (".npy", ".tif", ".tiff", ".h5", ".hdf5")

_MIN_GRAIN_DIAMETER_VOX = 4.0
_MIN_SHORT_AXIS_VOX = 3.0
_CONN26 = np.ones((3, 3, 3), dtype=bool)


# ---------------------------------------------------------------------------
# argument checks
# ---------------------------------------------------------------------------

def require_mask(mask):
    """``mask`` as a 3-D bool array; ValueError for another ndim, non-0/1 values or no voxel inside."""
    m = np.asarray(mask)
    if m.ndim != 3:
        raise ValueError(f"mask must be 3-D, got shape {m.shape}")
    if m.dtype != bool:
        if not np.isin(m, (0, 1)).all():
            raise ValueError("mask must be boolean or hold only 0 and 1")
        m = m.astype(bool)
    if not m.any():
        raise ValueError(f"mask of shape {m.shape} is empty: no voxel inside")
    return m


def _check_positive(name, value):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return value


def _check_pad(pad, minimum=0):
    if isinstance(pad, bool) or not isinstance(pad, numbers.Integral):
        raise TypeError(f"pad must be an integer number of voxels, got {pad!r}")
    if pad < minimum:
        raise ValueError(f"pad must be >= {minimum} voxels, got {pad!r}")
    return int(pad)


def _check_rotation(rotation):
    if rotation is None:
        return np.eye(3)
    r = np.asarray(rotation, dtype=float)
    if r.shape != (3, 3):
        raise ValueError(f"rotation must be a 3x3 matrix, got shape {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError(f"rotation must be finite, got {r.tolist()}")
    err = np.abs(r.T @ r - np.eye(3)).max()
    if err > 1e-6:
        raise ValueError(
            f"rotation must be orthogonal (R^T R = I), got max |R^T R - I| = {err:.3g}"
        )
    return r


# ---------------------------------------------------------------------------
# analytic shapes
# ---------------------------------------------------------------------------

def _centred_axis(extent):
    """Voxel-centre offsets of the smallest centred grid axis holding ``|x| <= extent``.

    Strategy: a grid of ``n`` voxels centred at ``(n - 1) / 2`` puts voxel centres on
    integers (``n`` odd) or half-integers (``n`` even); take the parity whose outermost
    inside centre is reached with fewer voxels.
    """
    n_odd = 2 * math.floor(extent) + 1
    n_even = 2 * math.floor(extent - 0.5) + 2 if extent >= 0.5 else n_odd + 1
    n = min(n_odd, n_even)
    return np.arange(n, dtype=float) - (n - 1) / 2.0


def ellipsoid(semi_axes_vox, *, rotation=None, pad=0):
    """Voxel mask of a solid ellipsoid centred in the smallest grid that holds it.

    A voxel is inside when its centre ``x`` (relative to the grid centre, in voxels)
    satisfies ``|(R^T x) / a| <= 1``.

    Parameters
    ----------
    semi_axes_vox : sequence of 3 float
        Semi-axes ``a`` of the ellipsoid along its own axes, in voxels, each > 0.
    rotation : array_like, shape (3, 3), optional
        Orthogonal matrix ``R`` mapping the ellipsoid's own axes to the grid axes
        (column ``k`` of ``R`` is the direction of semi-axis ``k`` in the grid).
        Default: identity.
    pad : int, optional
        Voxels of background added on every side (default 0: the grid is tight and
        the outermost inside voxels touch its border).

    Returns
    -------
    mask : ndarray of bool, shape (n0, n1, n2)
        ``n_a`` is the smallest count of centred voxels that holds every inside voxel
        centre along grid axis ``a``, plus ``2 * pad``.
    """
    a = np.asarray(semi_axes_vox, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"semi_axes_vox must hold 3 values, got shape {a.shape}")
    for k, ak in enumerate(a):
        _check_positive(f"semi_axes_vox[{k}]", ak)
    r = _check_rotation(rotation)
    pad = _check_pad(pad)
    # Half-extent of the rotated ellipsoid along grid axis i: sqrt(sum_k (R_ik a_k)^2).
    extent = np.sqrt(((r * a[None, :]) ** 2).sum(axis=1))
    axes = [_centred_axis(e) for e in extent]
    # Strategy: q(x) = sum_k ((R^T x)_k / a_k)^2 = x^T M x with M = R diag(1/a^2) R^T,
    # accumulated term by term on broadcast 1-D axes (no full coordinate arrays).
    m = (r / a[None, :] ** 2) @ r.T
    x0, x1, x2 = np.ix_(*axes)
    q = (m[0, 0] * x0 * x0 + m[1, 1] * x1 * x1 + m[2, 2] * x2 * x2
         + 2.0 * (m[0, 1] * x0 * x1 + m[0, 2] * x0 * x2 + m[1, 2] * x1 * x2))
    mask = q <= 1.0
    if pad:
        mask = np.pad(mask, pad)
    return mask


def sphere(diameter_vox, *, pad=0):
    """Voxel mask of a solid ball centred in the smallest cube grid that holds it.

    A voxel is inside when its centre is within ``diameter_vox / 2`` of the grid centre.

    Parameters
    ----------
    diameter_vox : float
        Diameter in voxels, > 0.
    pad : int, optional
        Voxels of background added on every side (default 0).

    Returns
    -------
    mask : ndarray of bool, shape (n, n, n)
        For an integer diameter ``d``, ``n = d + 2 * pad``.
    """
    d = _check_positive("diameter_vox", diameter_vox)
    return ellipsoid((d / 2.0,) * 3, pad=pad)


# ---------------------------------------------------------------------------
# procedural angular grains
# ---------------------------------------------------------------------------

def _random_directions(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _smooth_max(a, b, k):
    """Polynomial smooth maximum of level functions ``a`` and ``b`` (blend width ``k``)."""
    if k <= 0.0:
        return np.maximum(a, b)
    h = np.clip(0.5 + 0.5 * (a - b) / k, 0.0, 1.0)
    return b + (a - b) * h + k * h * (1.0 - h)


class _GrainShape:
    """Random level function of a unit grain: ``f(y) <= 0`` inside, ``y`` in body units.

    The body is a rounded star-shaped core ``|y| <= r(y / |y|)`` (radius ~1 with random
    smooth bumps and dents, at least 0.4) cut by random planes ``y . n_k <= h_k``. At
    angularity 0 each plane lies outside the core by the edge-blend width (it cuts
    nothing); with rising angularity it moves inward, up to a random 20-45 % of the
    core's support distance along its normal, and its edges sharpen (blend width
    0.2 (1 - angularity) body units).
    """

    def __init__(self, rng, angularity, n_faces):
        n_bumps = 12
        self.bump_dirs = _random_directions(rng, n_bumps).astype(np.float32)
        self.bump_amp = rng.uniform(-0.2, 0.2, size=n_bumps).astype(np.float32)
        self.bump_kappa = rng.uniform(2.0, 8.0, size=n_bumps).astype(np.float32)
        if n_faces is None:
            n_faces = int(rng.integers(10, 21))
        self.normals = _random_directions(rng, n_faces).astype(np.float32)
        cut = rng.uniform(0.2, 0.45, size=n_faces)
        # Support function of the core along each normal, from a dense set of its
        # surface points (Fibonacci directions).
        m = 4000
        z = 1.0 - (2.0 * np.arange(m) + 1.0) / m
        phi = np.arange(m) * math.pi * (3.0 - math.sqrt(5.0))
        rxy = np.sqrt(1.0 - z * z)
        u = np.stack([rxy * np.cos(phi), rxy * np.sin(phi), z], axis=1).astype(np.float32)
        surface = u * self._radius(u[:, 0], u[:, 1], u[:, 2], 1.0)[:, None]
        support = (surface @ self.normals.T).max(axis=0).astype(float)
        self.r_max = float(np.linalg.norm(surface, axis=1).max()) * 1.02
        self.edge_width = np.float32(0.2 * (1.0 - angularity))
        # Plane k lies at a fraction (1 - angularity * cut_k) of the support distance,
        # plus the blend width (so that at angularity 0 it cuts nothing).
        self.offsets = (support * (1.0 - angularity * cut) + self.edge_width).astype(np.float32)

    def _radius(self, y0, y1, y2, inv_rho):
        radius = np.float32(1.0)
        for d, amp, kap in zip(self.bump_dirs, self.bump_amp, self.bump_kappa):
            cos = (y0 * d[0] + y1 * d[1] + y2 * d[2]) * inv_rho
            radius = radius + amp * np.exp(kap * (cos - np.float32(1.0)))
        return np.maximum(radius, np.float32(0.4))

    def __call__(self, y0, y1, y2):
        """Level function on broadcast 1-D coordinate axes ``y0, y1, y2``."""
        rho = np.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        f = rho - self._radius(y0, y1, y2, 1.0 / np.maximum(rho, np.float32(1e-12)))
        for n, h in zip(self.normals, self.offsets):
            f = _smooth_max(f, y0 * n[0] + y1 * n[1] + y2 * n[2] - h, self.edge_width)
        return f


def _raster(shape_fn, form, scale_vox):
    """Voxelise ``shape_fn`` with ``scale_vox * form[a]`` voxels per body unit on axis ``a``."""
    s = scale_vox * np.asarray(form)
    axes = [_centred_axis(shape_fn.r_max * sa) for sa in s]
    y = np.ix_(*[(ax / sa).astype(np.float32) for ax, sa in zip(axes, s)])
    return shape_fn(*y) <= 0.0


def _clean(mask, pad):
    """Largest 26-connected component, holes filled, cropped, padded by ``pad``."""
    labels, n = ndimage.label(mask, structure=_CONN26)
    if n > 1:
        counts = np.bincount(labels.ravel())
        counts[0] = 0
        mask = labels == np.argmax(counts)
    box = ndimage.find_objects(mask.astype(np.uint8))[0]
    mask = ndimage.binary_fill_holes(mask[box])
    return np.pad(mask, pad)


def angular_grain(diameter_vox, *, angularity=0.5, elongation=1.0, flatness=1.0,
                  seed=0, n_faces=None, pad=1):
    """Voxel mask of a random angular grain that looks like a sand grain.

    The grain is a rounded star-shaped body (a ball with random smooth bumps and dents)
    cut by ``n_faces`` random planes; ``angularity`` blends between the two: at 0 the
    planes cut nothing and the grain is smooth and rounded, at 1 they cut to full depth
    with sharp edges and the grain is faceted. The body is then stretched to the
    requested form, reduced to its largest 26-connected component with holes filled,
    cropped, padded, and scaled so that its voxel volume matches that of a ball of
    ``diameter_vox`` (within 1 % from about 8 voxels across, so the diameter within
    0.3 %; below that the voxel count is too coarse and the best of five scalings is
    kept).

    Parameters
    ----------
    diameter_vox : float
        Volume-equivalent diameter ``(6 V / pi)^(1/3)`` in voxels, >= 4.
    angularity : float, optional
        In [0, 1]: 0 smooth rounded, 1 sharp faceted. Default 0.5.
    elongation : float, optional
        >= 1: ratio long / intermediate axis of the form (before cuts). The long axis
        lies along grid axis 0. Default 1.
    flatness : float, optional
        >= 1: ratio intermediate / short axis of the form (before cuts). The short
        axis lies along grid axis 2. Default 1.
    seed : int or numpy.random.SeedSequence, optional
        Seed of ``numpy.random.default_rng``; the same seed and arguments give the
        same mask. Default 0.
    n_faces : int, optional
        Number of cutting planes (>= 4). Default: drawn from 10..20 by the seed.
    pad : int, optional
        Voxels of background on every side, >= 1 (default 1).

    Returns
    -------
    mask : ndarray of bool, shape (n0, n1, n2)
        One 26-connected solid without cavities, touching no face of the array.

    Raises
    ------
    ValueError
        On a non-finite, non-positive or too small (< 4 voxels) diameter, angularity
        outside [0, 1], elongation or flatness < 1, or a form whose short axis would be
        thinner than 3 voxels.
    """
    d = _check_positive("diameter_vox", diameter_vox)
    if d < _MIN_GRAIN_DIAMETER_VOX:
        raise ValueError(
            f"diameter_vox must be >= {_MIN_GRAIN_DIAMETER_VOX:g} voxels, got {d!r}"
        )
    angularity = float(angularity)
    if not (0.0 <= angularity <= 1.0):  # also rejects NaN
        raise ValueError(f"angularity must be in [0, 1], got {angularity!r}")
    for name, value in (("elongation", elongation), ("flatness", flatness)):
        value = float(value)
        if not (math.isfinite(value) and value >= 1.0):
            raise ValueError(f"{name} must be finite and >= 1, got {value!r}")
    elongation, flatness = float(elongation), float(flatness)
    if n_faces is not None:
        if isinstance(n_faces, bool) or not isinstance(n_faces, numbers.Integral):
            raise TypeError(f"n_faces must be an integer, got {n_faces!r}")
        if n_faces < 4:
            raise ValueError(f"n_faces must be >= 4, got {n_faces!r}")
    pad = _check_pad(pad, minimum=1)
    # Form axes L : I : S = elongation : 1 : 1/flatness with L I S = 1.
    form = np.array([elongation, 1.0, 1.0 / flatness])
    form /= np.cbrt(form.prod())
    short = d * form[2]
    if short < _MIN_SHORT_AXIS_VOX:
        raise ValueError(
            f"grain too thin: diameter_vox={d!r}, elongation={elongation!r}, "
            f"flatness={flatness!r} give a short axis of {short:.3g} voxels "
            f"(< {_MIN_SHORT_AXIS_VOX:g}); raise diameter_vox"
        )

    rng = np.random.default_rng(seed)
    shape_fn = _GrainShape(rng, angularity, n_faces)
    target = math.pi / 6.0 * d ** 3
    # Strategy: the body's volume in body units comes from a coarse raster (about 24
    # voxels across); the fine raster is then scaled to the target volume and corrected
    # by the voxel count (volume ~ scale^3) until it is within 1 %.
    coarse = 12.0
    count = int(np.count_nonzero(_raster(shape_fn, form, coarse)))
    scale = coarse * np.cbrt(target / max(count, 1))
    best, best_err = None, math.inf
    for _ in range(5):
        raw = _raster(shape_fn, form, scale)
        count = int(np.count_nonzero(raw))
        if count:
            mask = _clean(raw, pad)
            count = int(np.count_nonzero(mask))
            err = abs(count / target - 1.0)
            if err < best_err:
                best, best_err = mask, err
            if err <= 0.01:
                break
        scale *= np.cbrt(target / max(count, 1))
    mask = best
    logger.debug("angular_grain: d=%g, %d voxels (target %.1f), shape %s",
                 d, mask.sum(), target, mask.shape)
    return mask


# ---------------------------------------------------------------------------
# loading and saving
# ---------------------------------------------------------------------------

def _suffix(path):
    suffix = path.suffix.lower()
    if suffix not in MASK_SUFFIXES:
        raise ValueError(
            f"unsupported mask file type {path.suffix!r} of {str(path)!r}; "
            f"use one of {', '.join(MASK_SUFFIXES)}"
        )
    return suffix


def _h5_datasets(h5file):
    import h5py

    names = []
    h5file.visititems(
        lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None
    )
    return names


def _read_h5(path, dataset):
    import h5py

    with h5py.File(path, "r") as f:
        names = _h5_datasets(f)
        if dataset is None:
            if len(names) != 1:
                raise ValueError(
                    f"{str(path)!r} holds {len(names)} datasets "
                    f"({', '.join(names) or 'none'}); choose one with dataset="
                )
            dataset = names[0]
        elif dataset.strip("/") not in names:
            raise ValueError(
                f"{str(path)!r} has no dataset {dataset!r}; it holds: "
                f"{', '.join(names) or 'none'}"
            )
        return f[dataset][()]


def _read_tiff(path):
    """A TIFF stack; tifffile only logs a truncated stack (and returns its first pages): that is an error here."""
    import logging

    import tifffile

    class _Catch(logging.Handler):
        def __init__(self):
            super().__init__(logging.WARNING)
            self.messages = []

        def emit(self, record):
            self.messages.append(record.getMessage())

    catch = _Catch()
    tlog = logging.getLogger("tifffile")
    tlog.addHandler(catch)
    try:
        image = tifffile.imread(path)
    finally:
        tlog.removeHandler(catch)
    if catch.messages:
        raise ValueError(f"the stack is damaged (tifffile: {catch.messages[0]})")
    return image


def _read_image(path, suffix, dataset):
    """The array in ``path``; a truncated, garbage or pickled file gives a ValueError naming the path."""
    try:
        if suffix == ".npy":
            image = np.load(path, allow_pickle=False)
        elif suffix in (".tif", ".tiff"):
            image = _read_tiff(path)
        else:
            image = _read_h5(path, dataset)
        image = np.asarray(image)
    except ValueError as exc:
        text = str(exc)
        if str(path) in text:  # our own message about the file (datasets)
            raise
        if "pickled data" in text:
            text = "it has no .npy header (garbage, or pickled Python objects), so it is not a voxel array"
        elif "Object arrays" in text:
            text = "it holds an array of Python objects, not a voxel array"
        raise ValueError(f"{str(path)!r} cannot be read as a {suffix} image: {text}; is the file complete?") from None
    except (OSError, EOFError) as exc:
        raise ValueError(f"{str(path)!r} cannot be read as a {suffix} image ({exc}); it is truncated or not "
                         f"a {suffix} file") from None
    except Exception as exc:  # tifffile's own error types (TiffFileError, ...), h5py's KeyError
        raise ValueError(f"{str(path)!r} cannot be read as a {suffix} image ({type(exc).__name__}: {exc}); "
                         f"it is truncated or not a {suffix} file") from None
    if image.dtype.kind not in "biuf":
        raise ValueError(f"{str(path)!r} holds an array of dtype {image.dtype}, not a voxel image")
    return image


def load_mask(path, *, dataset=None, threshold=None):
    """Read a 3-D binary grain image as a boolean mask.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.npy`` array, a ``.tif``/``.tiff`` stack (pages along axis 0, read with
        tifffile) or a ``.h5``/``.hdf5`` file (h5py).
    dataset : str, optional
        Name of the HDF5 dataset; needed when the file holds more than one.
    threshold : float, optional
        Segment a grey-level image: voxels with values ``> threshold`` are inside.
        Without it the image must already be binary: bool, values in {0, 1} or in
        {0, 255} (the non-zero value is inside).

    Returns
    -------
    mask : ndarray of bool, shape (n0, n1, n2)
        The image's axes as stored (axis 0 = grid axis i), C-contiguous.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        On an unsupported suffix, a truncated, garbage or pickled file (naming it), an
        ambiguous or missing HDF5 dataset, an image that is not 3-D, a non-binary image
        without ``threshold``, or an empty mask.
    """
    path = Path(os.fspath(path))
    suffix = _suffix(path)
    if not path.is_file():
        raise FileNotFoundError(f"no mask file at {str(path)!r}")
    if dataset is not None and suffix not in (".h5", ".hdf5"):
        raise ValueError(f"dataset={dataset!r} only applies to HDF5 files, not {str(path)!r}")
    image = _read_image(path, suffix, dataset)
    if image.ndim != 3:
        raise ValueError(
            f"{str(path)!r} holds an image of shape {image.shape}; a grain mask must be 3-D"
        )
    if threshold is not None:
        threshold = float(threshold)
        if not math.isfinite(threshold):
            raise ValueError(f"threshold must be finite, got {threshold!r}")
        mask = image > threshold
    elif image.dtype == bool:
        mask = image
    else:
        values = np.unique(image)
        if values.size <= 2 and set(values.tolist()) <= {0, 1}:
            mask = image == 1
        elif values.size <= 2 and set(values.tolist()) <= {0, 255}:
            mask = image == 255
        else:
            shown = ", ".join(f"{v:g}" for v in values[:5].tolist())
            raise ValueError(
                f"{str(path)!r} is not a binary image: {values.size} distinct values "
                f"({shown}{', ...' if values.size > 5 else ''}); expected bool, {{0, 1}} "
                f"or {{0, 255}}. Segment it with threshold= (voxels > threshold are inside)"
            )
    if not mask.any():
        raise ValueError(
            f"{str(path)!r} holds an empty mask of shape {image.shape}: no voxel inside"
        )
    return np.ascontiguousarray(mask, dtype=bool)


def save_mask(path, mask, *, dataset="mask"):
    """Write a 3-D boolean mask so that :func:`load_mask` reads it back exactly.

    ``.npy`` stores bool, ``.tif``/``.tiff`` a uint8 stack with 0/255 (viewable in
    ImageJ/Fiji), ``.h5``/``.hdf5`` a gzip-compressed uint8 dataset with 0/1 named
    ``dataset``. An existing file is overwritten.

    Parameters
    ----------
    path : str or os.PathLike
        Target file; the suffix selects the format.
    mask : array_like of bool or {0, 1}, shape (n0, n1, n2)
        Non-empty grain mask.
    dataset : str, optional
        HDF5 dataset name (default ``"mask"``).

    Returns
    -------
    path : pathlib.Path
        The written file.
    """
    path = Path(os.fspath(path))
    suffix = _suffix(path)
    m = require_mask(mask)
    if suffix == ".npy":
        with open(path, "wb") as f:
            np.save(f, np.ascontiguousarray(m), allow_pickle=False)
    elif suffix in (".tif", ".tiff"):
        import tifffile

        tifffile.imwrite(path, m.astype(np.uint8) * np.uint8(255))
    else:
        import h5py

        with h5py.File(path, "w") as f:
            f.create_dataset(dataset, data=m.astype(np.uint8), compression="gzip")
    return path
