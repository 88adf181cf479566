"""The VTK side of the run outputs: wall quads, the units in each frame's FieldData, the ParaView collection.

Contract: private helpers of :class:`idem_yade.results.output.Recorder` (which writes the
frames; the layout is in :mod:`idem_yade.results.output`'s docstring).
"""

from __future__ import annotations

import os
from xml.sax.saxutils import quoteattr

import numpy as np

__all__ = ["VTK_UNITS"]


def _plane_basis(n):
    """Two unit vectors u, v in the plane of unit normal n with u × v = n."""
    e = np.zeros(3)
    e[int(np.argmin(np.abs(n)))] = 1.0
    u = e - np.dot(e, n) * n
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def _wall_quad(point, normal, box):
    """(4, 3) corners of the rectangle in a wall's plane covering the box's projection."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    u, v = _plane_basis(n)
    lo, hi = box
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    rel = corners - point
    a, b = rel @ u, rel @ v
    return point + np.array([
        a.min() * u + b.min() * v, a.max() * u + b.min() * v,
        a.max() * u + b.max() * v, a.min() * u + b.max() * v,
    ])


#: Units of the VTK frames' data (points, point and cell data), by field name; written into
#: each ``.vtu``'s FieldData (:func:`_add_units`). "—" for ids, flags and kinds.
VTK_UNITS = {"points": "m", "velocity": "m/s", "angular_velocity": "rad/s", "body_id": "—", "parent_id": "—",
             "generation": "—", "original_id": "—", "kind": "—", "fracture": "—"}


def _add_units(path, names):
    """Put the units of ``names`` into the FieldData of the ``.vtu`` at ``path``.

    One UInt8 array per field, named ``"<field> [<unit>]"`` (what ParaView's Information
    panel lists) and holding the unit's UTF-8 bytes (what a program reads:
    ``bytes(mesh.field_data["velocity [m/s]"]).decode()``). Numeric arrays, so that
    every VTK reader (meshio included) reads the file as before.
    """
    import base64
    import zlib

    arrays = []
    for name in ("points", *names):
        unit = VTK_UNITS[name]
        raw = unit.encode("utf-8")
        # the file's own encoding (meshio's): binary, one zlib block behind a UInt32 header
        packed = zlib.compress(raw)
        header = np.array([1, 32768, len(raw), len(packed)], dtype=np.uint32).tobytes()  # native, as the file says
        data = base64.b64encode(header).decode() + base64.b64encode(packed).decode()
        arrays.append(f'<DataArray type="UInt8" Name={quoteattr(f"{name} [{unit}]")} NumberOfTuples='
                      f'"{len(raw)}" format="binary">{data}</DataArray>')
    text = path.read_text(encoding="utf-8")
    tag = "<UnstructuredGrid>"
    k = text.index(tag) + len(tag)
    path.write_text(text[:k] + "<FieldData>" + "".join(arrays) + "</FieldData>" + text[k:], encoding="utf-8")


def _write_pvd(path, frames):
    """Write a ParaView collection (atomically): ``frames`` = [(time, file name), ...]."""
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             "  <Collection>"]
    for t, name in frames:
        lines.append(f'    <DataSet timestep="{t!r}" group="" part="0" file={quoteattr(name)}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines), encoding="utf-8")
    os.replace(tmp, path)
