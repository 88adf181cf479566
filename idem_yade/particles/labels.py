"""Labelled 3-D images (a segmented CT scan): one grain per label, each in its imaged place.

Contract: a labelled image is a 3-D integer array, 0 for the background (pores) and
``k >= 1`` for the voxels of grain ``k`` (the output of a watershed segmentation, e.g.
``skimage.segmentation.watershed`` or SPAM's ``spam.label``). :func:`load_labels` reads one
from ``.npy``, ``.tif``/``.tiff`` or ``.h5``/``.hdf5``; :func:`label_masks` cuts it into
one cropped boolean mask per label with the index of the crop in the image; and
:func:`particles_from_labels` turns each into an
:class:`~idem_yade.particles.particle.ImageParticle` placed where it was imaged. The image
frame is the grid frame of docs/design.md §3: voxel ``(i, j, k)`` has its centre at
``voxel_size * (i, j, k)`` (m), axis 0 = x, 1 = y, 2 = z (z up, the loading axis of an
oedometer). A grain's world position is its centroid in that frame and its orientation
its principal axes (body → image).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from .grains import _read_h5, _suffix
from .particle import ImageParticle, as_binary_mask

__all__ = ["LabelledGrain", "PlacedParticle", "load_labels", "save_labels", "label_masks", "particles_from_labels"]

log = logging.getLogger(__name__)

_STRUCT26 = np.ones((3, 3, 3), dtype=bool)


@dataclass(frozen=True)
class LabelledGrain:
    """One label of a labelled image, cropped.

    Attributes
    ----------
    label : int
        The label value in the image.
    mask : (a, b, c) bool
        The grain's voxels in its bounding box (no padding).
    offset : (3,) int
        Image index of ``mask[0, 0, 0]``.
    n_voxels : int
    """

    label: int
    mask: np.ndarray
    offset: np.ndarray
    n_voxels: int


@dataclass(frozen=True)
class PlacedParticle:
    """A grain of a labelled image as a particle in the image frame.

    Attributes
    ----------
    label : int
    particle : ImageParticle
    pos : (3,) float
        Centroid in the image frame, m.
    rotation : (3, 3) float
        Body → image rotation (the particle's principal axes).
    """

    label: int
    particle: ImageParticle
    pos: np.ndarray
    rotation: np.ndarray


def load_labels(path, *, dataset=None):
    """Read a labelled 3-D image (0 background, 1..K grains).

    Parameters
    ----------
    path : str or os.PathLike
        ``.npy``, ``.tif``/``.tiff`` (pages along axis 0, tifffile) or ``.h5``/``.hdf5``.
    dataset : str, optional
        HDF5 dataset name; needed when the file holds more than one.

    Returns
    -------
    labels : (n0, n1, n2) int64
        The image's axes as stored (axis 0 = x).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        An unsupported suffix, an image that is not 3-D, non-integer or negative values,
        or no grain at all.
    """
    path = Path(os.fspath(path))
    suffix = _suffix(path)
    if not path.is_file():
        raise FileNotFoundError(f"no labelled image at {str(path)!r}")
    if dataset is not None and suffix not in (".h5", ".hdf5"):
        raise ValueError(f"dataset={dataset!r} only applies to HDF5 files, not {str(path)!r}")
    if suffix == ".npy":
        image = np.load(path, allow_pickle=False)
    elif suffix in (".tif", ".tiff"):
        import tifffile

        image = tifffile.imread(path)
    else:
        image = _read_h5(path, dataset)
    return _check_labels(np.asarray(image), str(path))


def _check_labels(image, where="labels"):
    if image.ndim != 3:
        raise ValueError(f"{where} holds an image of shape {image.shape}; a labelled image must be 3-D")
    if image.dtype == bool:
        raise ValueError(f"{where} is a binary image; a labelled image has one integer label per grain "
                         "(label it first, e.g. scipy.ndimage.label or a watershed)")
    if np.issubdtype(image.dtype, np.floating):
        if not np.all(np.isfinite(image)) or not np.all(image == np.round(image)):
            raise ValueError(f"{where} has non-integer values; labels must be integers (0 = background)")
    elif not np.issubdtype(image.dtype, np.integer):
        raise ValueError(f"{where} has dtype {image.dtype}; labels must be integers (0 = background)")
    lab = image.astype(np.int64)
    if lab.min() < 0:
        raise ValueError(f"{where} has negative labels (min {int(lab.min())}); 0 is the background, grains are >= 1")
    if lab.max() == 0:
        raise ValueError(f"{where} of shape {lab.shape} has no grain: every voxel is 0 (background)")
    return np.ascontiguousarray(lab)


def save_labels(path, labels, *, dataset="labels"):
    """Write a labelled image so that :func:`load_labels` reads it back exactly.

    ``.npy`` keeps the integer dtype; ``.tif`` a uint16 (or uint32) stack; ``.h5`` a
    gzip-compressed dataset named ``dataset``. The folder is made if needed. Returns the path.
    """
    path = Path(os.fspath(path))
    suffix = _suffix(path)
    lab = _check_labels(np.asarray(labels))
    path.parent.mkdir(parents=True, exist_ok=True)
    small = lab.astype(np.uint16) if lab.max() < 2**16 else lab.astype(np.uint32)
    if suffix == ".npy":
        with open(path, "wb") as f:
            np.save(f, lab, allow_pickle=False)
    elif suffix in (".tif", ".tiff"):
        import tifffile

        tifffile.imwrite(path, small)
    else:
        import h5py

        with h5py.File(path, "w") as f:
            f.create_dataset(dataset, data=small, compression="gzip")
    return path


def label_masks(labels, *, min_voxels=1, largest_component=False, erode=0):
    """One cropped mask per label of a labelled image.

    Parameters
    ----------
    labels : (n0, n1, n2) int array
        0 background, ``k >= 1`` grain ``k``.
    min_voxels : int
        Labels with fewer voxels are left out: specks of a segmentation. One WARNING
        log line gives their count and ids (with their voxel counts).
    largest_component : bool
        A label made of several 26-connected pieces is refused (ValueError naming it)
        unless True, in which case its largest piece is kept.
    erode : int
        Erode each grain by this many voxels (26-connected structuring element) before
        cropping: a segmentation gives touching grains whose smoothed surfaces may
        overlap by a fraction of a voxel; one voxel of erosion separates them. An image
        correction, hence in voxels.

    Returns
    -------
    list of LabelledGrain
        In increasing label order.
    """
    lab = _check_labels(np.asarray(labels))
    min_voxels = int(min_voxels)
    erode = int(erode)
    if min_voxels < 1:
        raise ValueError(f"min_voxels must be >= 1, got {min_voxels!r}")
    if erode < 0:
        raise ValueError(f"erode must be >= 0 voxels, got {erode!r}")
    out, dropped = [], []
    for k, box in enumerate(ndimage.find_objects(lab), start=1):
        if box is None:
            continue
        lo = np.array([s.start for s in box])
        m = lab[box] == k
        if erode:
            m = ndimage.binary_erosion(np.pad(m, 1), structure=_STRUCT26, iterations=erode)[1:-1, 1:-1, 1:-1]
        n = int(np.count_nonzero(m))
        if n < min_voxels:
            dropped.append((k, n))
            continue
        m = as_binary_mask(m, largest_component=largest_component, name=f"label {k}")
        nz = np.nonzero(m)
        a = np.array([v.min() for v in nz])
        b = np.array([v.max() for v in nz]) + 1
        m = np.ascontiguousarray(m[a[0]:b[0], a[1]:b[1], a[2]:b[2]])
        out.append(LabelledGrain(k, m, lo + a, int(np.count_nonzero(m))))
    if dropped:
        shown = ", ".join(f"{k} ({n} voxels)" for k, n in dropped[:20]) + (", ..." if len(dropped) > 20 else "")
        log.warning("%d labels of the image have fewer than min_voxels = %d voxels and are left out: %s",
                    len(dropped), min_voxels, shown)
    if not out:
        raise ValueError(f"no label of the image has at least min_voxels = {min_voxels} voxels")
    return out


def particles_from_labels(labels, voxel_size, *, density, min_voxels=64, largest_component=False, erode=0,
                          **particle_options):
    """The grains of a labelled image as particles in their imaged places.

    Parameters
    ----------
    labels : (n0, n1, n2) int array, or a path for :func:`load_labels`
    voxel_size : float
        Voxel edge of the image, m.
    density : float
        Grain density, kg/m³.
    min_voxels, largest_component, erode :
        As :func:`label_masks` (default ``min_voxels`` 64: smaller specks cannot be
        resolved as grains).
    **particle_options
        Passed to :meth:`ImageParticle.from_mask` (``smoothing``, ``node_spacing``, ...).

    Returns
    -------
    list of PlacedParticle
        ``pos`` is the grain's centroid in the image frame (m) and ``rotation`` its
        principal axes: placing the particle at ``pos`` with ``rotation`` puts every
        voxel back where it was imaged.
    """
    if isinstance(labels, (str, os.PathLike)):
        labels = load_labels(labels)
    h = float(voxel_size)
    if not (math.isfinite(h) and h > 0.0):
        raise ValueError(f"voxel_size must be a finite positive length in m, got {voxel_size!r}")
    placed = []
    for g in label_masks(labels, min_voxels=min_voxels, largest_component=largest_component, erode=erode):
        try:
            p = ImageParticle.from_mask(g.mask, h, density=density, origin=h * g.offset, **particle_options)
        except ValueError as exc:
            raise ValueError(f"label {g.label}: {exc}") from None
        placed.append(PlacedParticle(g.label, p, np.array(p.centroid, dtype=np.float64), np.array(p.axes)))
    return placed
