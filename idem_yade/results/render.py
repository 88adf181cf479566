"""3D renderings of the grains (the paper's Figs. 8, 12-14 and 20), off-screen with VTK, as PNG files.

Contract: :func:`render` draws a :class:`Scene` - triangle surfaces in the world frame
(m), each tagged with its original grain and its fracture faces, the walls and the
domain box - from one of :data:`VIEWS` into an RGB array (:class:`Rendered`);
:func:`render_run` reads a run's VTK series (``<out>/vtk/grains.pvd``, written by
:class:`idem_yade.results.output.Recorder`) and writes ``<out>/plots/render_<when>.png``
at chosen frames (the start, the first fracture, the end), each with the perspective
view and the YZ and XZ side views. Nothing here runs or changes a simulation.

Colours: one per original grain (:func:`idem_yade.results.palette.grain_colour`, the
YADE view's too), every fragment in its original grain's colour and its fracture faces in a
darker shade of it (the VTK cell data ``fracture``); walls drawn by their edges (lines
in the side views), the loading plates also filled in translucent grey.

Display: Debian's VTK (python3-vtk9) draws through an X server even off-screen. Where
``DISPLAY`` names no usable server, a private virtual one is started for the time of
the first rendering (``Xvfb :N``, Debian package xvfb, on a display number of its own) and kept for the
process's lifetime (VTK keeps its X connection), ended with it. The
display is checked with libX11 before VTK touches it (VTK aborts the process on a bad
display); with neither a display nor Xvfb, :class:`RenderUnavailable` says so.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import ctypes.util
import logging
import math
import os
import shutil
import signal
import subprocess
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import analysis as _an
from ._format import caption
from .palette import grain_colour

__all__ = [
    "Surface",
    "Scene",
    "Rendered",
    "RenderUnavailable",
    "VIEWS",
    "RENDER_STEPS",
    "scene_from_vtu",
    "scene_from_particles",
    "render",
    "write_png",
    "render_run",
]

log = logging.getLogger(__name__)

#: Views of :func:`render`: name -> (direction from the scene's centre to the camera,
#: view-up, parallel projection, title). The side views look along -x (YZ plane: y to
#: the right, z up, the paper's Fig. 13) and along +y (XZ plane: x to the right, z
#: up, Fig. 14).
VIEWS = {
    "perspective": ((1.0, -1.5, 0.85), (0.0, 0.0, 1.0), False, "perspective"),
    "yz": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), True, "YZ side view (along −x; y →, z ↑)"),
    "xz": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0), True, "XZ side view (along +y; x →, z ↑)"),
}

#: Frames :func:`render_run` draws, as ``plots/render_<name>.png``.
RENDER_STEPS = ("start", "first_fracture", "end")

#: Shade of a fracture face relative to its grain's colour.
FRACTURE_SHADE = 0.5

_BACKGROUND = (1.0, 1.0, 1.0)
_WALL_RGB = (0.55, 0.55, 0.55)


class RenderUnavailable(RuntimeError):
    """No X display to render on, and no Xvfb to start one."""


# ---------------------------------------------------------------------------
# what is drawn
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Surface:
    """One grain's closed triangle surface, world frame.

    Attributes
    ----------
    verts : (V, 3) float64
        Vertices, m.
    faces : (F, 3) int64
        Triangles, indices into ``verts``.
    original_id : int
        Original grain (sets the colour).
    fracture : (F,) bool
        Triangles on fracture faces (drawn darker).
    body_id : int
        The grain's own id (-1 if unknown).
    fine : bool
        A fine body (unbreakable, below the minimum fragment; VTK ``kind`` 2): drawn all in
        the fracture shade of its original grain's colour.
    """

    verts: np.ndarray
    faces: np.ndarray
    original_id: int
    fracture: np.ndarray
    body_id: int = -1
    fine: bool = False

    def __post_init__(self):
        v = np.ascontiguousarray(self.verts, dtype=np.float64)
        f = np.ascontiguousarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"Surface.verts must have shape (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"Surface.faces must have shape (F, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
            raise ValueError(f"Surface.faces index vertices outside 0..{v.shape[0] - 1}")
        fr = np.zeros(f.shape[0], dtype=bool) if self.fracture is None else np.asarray(self.fracture, dtype=bool)
        if fr.shape != (f.shape[0],):
            raise ValueError(f"Surface.fracture must have shape ({f.shape[0]},), got {fr.shape}")
        object.__setattr__(self, "verts", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "fracture", fr)
        object.__setattr__(self, "original_id", int(self.original_id))
        object.__setattr__(self, "body_id", int(self.body_id))
        object.__setattr__(self, "fine", bool(self.fine))


@dataclass(frozen=True, eq=False)
class Scene:
    """What :func:`render` draws: grain surfaces, walls and the domain box (world frame, m).

    Attributes
    ----------
    surfaces : tuple of Surface
    walls : tuple of (4, 3) float64 arrays
        Wall rectangles (corners in order).
    box : (2, 3) float64 or None
        ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``: drawn as an outline and used to
        frame the views (so that frames of one run are framed alike); None: the
        surfaces' bounds.
    """

    surfaces: tuple
    walls: tuple = ()
    box: np.ndarray | None = None

    def bounds(self):
        """(2, 3) box framing the scene: ``box`` if given, else the surfaces' and walls' extent."""
        if self.box is not None:
            return np.asarray(self.box, dtype=np.float64)
        pts = [s.verts for s in self.surfaces if s.verts.size] + [np.asarray(w) for w in self.walls]
        if not pts:
            raise ValueError("an empty scene (no surface, no wall, no box) has no bounds")
        allp = np.concatenate(pts)
        return np.array([allp.min(axis=0), allp.max(axis=0)])


def scene_from_vtu(path, *, box=None):
    """The :class:`Scene` of one VTK frame written by :class:`~idem_yade.results.output.Recorder`.

    Triangles are grouped into grains by their ``body_id`` cell data; quads with
    ``kind`` = 1 are walls. Files without a ``fracture`` array (older runs) show no
    fracture faces.
    """
    import meshio

    mesh = meshio.read(path)
    surfaces, walls = [], []
    for k, block in enumerate(mesh.cells):
        data = {name: arrays[k] for name, arrays in mesh.cell_data.items()}
        if block.type == "triangle":
            tri = np.asarray(block.data, dtype=np.int64)
            body = np.asarray(data.get("body_id", np.full(len(tri), -1)), dtype=np.int64).reshape(-1)
            orig = np.asarray(data.get("original_id", np.zeros(len(tri))), dtype=np.int64).reshape(-1)
            frac = np.asarray(data.get("fracture", np.zeros(len(tri))), dtype=np.int64).reshape(-1) > 0
            kind = np.asarray(data.get("kind", np.zeros(len(tri))), dtype=np.int64).reshape(-1)
            for b in np.unique(body):
                sel = body == b
                used, inverse = np.unique(tri[sel], return_inverse=True)
                surfaces.append(Surface(mesh.points[used], inverse.reshape(-1, 3), int(orig[sel][0]), frac[sel],
                                        body_id=int(b), fine=bool(kind[sel][0] == 2)))
        elif block.type == "quad":
            kind = np.asarray(data.get("kind", np.ones(len(block.data))), dtype=np.int64).reshape(-1)
            for quad, kd in zip(block.data, kind):
                if kd == 1:
                    walls.append(np.asarray(mesh.points[quad], dtype=np.float64))
    return Scene(tuple(surfaces), tuple(walls), None if box is None else np.asarray(box, dtype=np.float64))


def scene_from_particles(particles, pos, quat, *, original_ids=None, box=None, walls=()):
    """A :class:`Scene` of particles placed in the world (their marching-cubes surfaces).

    Parameters
    ----------
    particles : sequence of ImageParticle
    pos : (G, 3) float
        World centroids, m.
    quat : (G, 4) float
        Orientations ``(w, x, y, z)``, body → world.
    original_ids : (G,) int or None
        Colour of each grain; None → 0, 1, 2, ...
    box : (2, 3) or None
        Domain box (see :class:`Scene`).
    walls : sequence of (4, 3) arrays
        Wall rectangles.
    """
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 3)
    rot = _an.quat_to_matrix(np.asarray(quat, dtype=np.float64).reshape(-1, 4))
    parts = list(particles)
    if not (len(parts) == pos.shape[0] == rot.shape[0]):
        raise ValueError(f"{len(parts)} particles, {pos.shape[0]} positions and {rot.shape[0]} orientations")
    orig = np.arange(len(parts)) if original_ids is None else np.asarray(original_ids, dtype=np.int64)
    surfaces = []
    for p, x, r, o in zip(parts, pos, rot, orig):
        verts, faces = p.surface_mesh(frame="body")
        surfaces.append(Surface(x + verts @ r.T, faces, int(o), np.zeros(len(faces), dtype=bool)))
    return Scene(tuple(surfaces), tuple(np.asarray(w, dtype=np.float64) for w in walls),
                 None if box is None else np.asarray(box, dtype=np.float64))


# ---------------------------------------------------------------------------
# the display VTK draws on
# ---------------------------------------------------------------------------

def _x_display_works(name):
    """Whether libX11 can open display ``name`` (without VTK, which would abort on failure)."""
    if not name:
        return False
    lib = ctypes.util.find_library("X11")
    if lib is None:
        return False
    x11 = ctypes.CDLL(lib)
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
    handle = x11.XOpenDisplay(name.encode())
    if not handle:
        return False
    x11.XCloseDisplay(handle)
    return True


class _Display:
    """The X display VTK renders on: ``DISPLAY`` if usable, else a private Xvfb (re-entrant)."""

    depth = 0
    proc = None
    saved = None
    name = None

    @classmethod
    @contextlib.contextmanager
    def session(cls):
        if cls.depth == 0:
            cls._open()
        cls.depth += 1
        try:
            yield
        finally:
            cls.depth -= 1
            if cls.depth == 0:
                cls._close()

    @classmethod
    def _open(cls):
        current = os.environ.get("DISPLAY")
        if _x_display_works(current):
            return
        if cls.proc is not None and cls.proc.poll() is None:
            # the private server lives as long as this process: VTK keeps its X
            # connection between windows, and a server stopped and started again (on
            # a display number another one may have taken) aborts the process
            cls.saved = current
            os.environ["DISPLAY"] = cls.name
            return
        xvfb = shutil.which("Xvfb")
        if xvfb is None:
            raise RenderUnavailable(
                f"no X display to render on (DISPLAY={current!r}) and no Xvfb to start one: "
                "install the Debian package xvfb, or run under xvfb-run")
        proc, name = _start_xvfb(xvfb)
        cls.proc, cls.saved, cls.name = proc, current, name
        atexit.register(cls._stop)
        os.environ["DISPLAY"] = name
        log.debug("rendering on a private Xvfb display %s", name)

    @classmethod
    def _close(cls):
        """Give ``DISPLAY`` back as it was; the private server stays up for the next rendering."""
        if cls.proc is None:
            return
        if cls.saved is None:
            os.environ.pop("DISPLAY", None)
        else:
            os.environ["DISPLAY"] = cls.saved
        cls.saved = None

    @classmethod
    def _stop(cls):
        """Stop the private server (at exit)."""
        if cls.proc is None:
            return
        cls.proc.terminate()
        try:
            cls.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            cls.proc.kill()
            cls.proc.wait()
        cls.proc = None


def _start_xvfb(xvfb, *, tries=40):
    """Start a private Xvfb on a display number of its own; return ``(process, ":N")``.

    Strategy: several processes may start one at the same moment (a test suite, an
    ensemble), and two ``Xvfb -displayfd`` started together can both report the same
    display, the loser exiting at once — its parent would then draw on the other's
    server and abort when that one stops. So each process tries explicit numbers from
    one derived from its pid, and takes a number only when *its own* server is still
    running once the display answers. ``-noreset``: by default an X server resets when
    its last client leaves, and a window opened during that reset (slow on a loaded
    machine) makes VTK abort.
    """
    import time

    first = 100 + (os.getpid() * 7) % 800
    for k in range(tries):
        number = first + k
        if os.path.exists(f"/tmp/.X{number}-lock"):
            continue
        proc = subprocess.Popen(
            [xvfb, f":{number}", "-screen", "0", "1600x1200x24", "-nolisten", "tcp", "-noreset"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            preexec_fn=_die_with_parent)
        name = f":{number}"
        deadline = time.monotonic() + 10.0
        while proc.poll() is None and time.monotonic() < deadline:
            if os.path.exists(f"/tmp/.X11-unix/X{number}") and _x_display_works(name):
                time.sleep(0.05)
                if proc.poll() is None:
                    return proc, name
                break
            time.sleep(0.05)
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=10)
    raise RenderUnavailable(f"could not start a private Xvfb on displays :{first} to :{first + tries - 1}")


def _die_with_parent():
    """In the Xvfb child: ask the kernel to end it when this process ends, even by SIGKILL."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


# ---------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Rendered:
    """One rendered view.

    Attributes
    ----------
    image : (H, W, 3) uint8
        RGB, row 0 at the top.
    view : str
        Key of :data:`VIEWS`.
    matrix : (4, 4) float64
        World (m, homogeneous) → normalised device coordinates of the camera.
    """

    image: np.ndarray
    view: str
    matrix: np.ndarray

    def pixels(self, points):
        """(N, 2) pixel coordinates (column, row from the top) of world points (m)."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        h = np.c_[p, np.ones(len(p))] @ self.matrix.T
        ndc = h[:, :3] / h[:, 3:4]
        height, width = self.image.shape[:2]
        return np.stack([(ndc[:, 0] + 1.0) * 0.5 * width, (1.0 - ndc[:, 1]) * 0.5 * height], axis=1)


def _polydata(verts, faces, rgb):
    import vtk
    from vtk.util import numpy_support as nps

    pts = vtk.vtkPoints()
    pts.SetData(nps.numpy_to_vtk(np.ascontiguousarray(verts, dtype=np.float64), deep=True))
    n = faces.shape[0]
    offsets = nps.numpy_to_vtkIdTypeArray(np.arange(0, 3 * n + 1, 3, dtype=np.int64), deep=True)
    conn = nps.numpy_to_vtkIdTypeArray(np.ascontiguousarray(faces, dtype=np.int64).reshape(-1), deep=True)
    cells = vtk.vtkCellArray()
    cells.SetData(offsets, conn)
    poly = vtk.vtkPolyData()
    poly.SetPoints(pts)
    poly.SetPolys(cells)
    colours = nps.numpy_to_vtk(np.ascontiguousarray(rgb, dtype=np.uint8), deep=True,
                               array_type=vtk.VTK_UNSIGNED_CHAR)
    colours.SetName("rgb")
    poly.GetCellData().SetScalars(colours)
    return poly


def _grain_actor(scene, colours):
    import vtk

    verts, faces, rgb, n = [], [], [], 0
    for s in scene.surfaces:
        base = np.asarray(colours.get(s.original_id) if colours and s.original_id in colours
                          else grain_colour(s.original_id), dtype=np.float64)
        c = np.tile(base, (s.faces.shape[0], 1))
        c[np.ones(len(c), dtype=bool) if s.fine else s.fracture] *= FRACTURE_SHADE
        verts.append(s.verts)
        faces.append(s.faces + n)
        rgb.append(np.clip(np.rint(255.0 * c), 0, 255))
        n += s.verts.shape[0]
    if not verts:
        return None
    poly = _polydata(np.concatenate(verts), np.concatenate(faces), np.concatenate(rgb))
    normals = vtk.vtkPolyDataNormals()
    normals.SetInputData(poly)
    normals.SetFeatureAngle(75.0)
    normals.ConsistencyOn()
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputConnection(normals.GetOutputPort())
    mapper.SetScalarModeToUseCellData()
    mapper.SetColorModeToDirectScalars()
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    prop = actor.GetProperty()
    prop.SetAmbient(0.25)
    prop.SetDiffuse(0.75)
    prop.SetSpecular(0.15)
    prop.SetSpecularPower(20.0)
    return actor


def _wall_actors(scene):
    """Walls: every rectangle's edges as dark lines, and the plates (normal along z) filled, translucent."""
    import vtk

    if not scene.walls:
        return []
    verts = np.concatenate(scene.walls)
    quads = np.arange(verts.shape[0], dtype=np.int64).reshape(-1, 4)
    actors = []
    normals = np.array([np.cross(w[1] - w[0], w[3] - w[0]) for w in scene.walls])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    plates = quads[np.abs(normals[:, 2]) > 0.9]
    if plates.size:
        faces = np.concatenate([plates[:, [0, 1, 2]], plates[:, [0, 2, 3]]])
        rgb = np.tile(np.rint(255.0 * np.array(_WALL_RGB)), (faces.shape[0], 1))
        mapper = vtk.vtkPolyDataMapper()
        mapper.SetInputData(_polydata(verts, faces, rgb))
        mapper.SetScalarModeToUseCellData()
        mapper.SetColorModeToDirectScalars()
        fill = vtk.vtkActor()
        fill.SetMapper(mapper)
        fill.GetProperty().SetOpacity(0.25)
        fill.GetProperty().LightingOff()
        actors.append(fill)
    # the edges of every rectangle (not its diagonals): lines, visible edge-on in the side views
    pts = vtk.vtkPoints()
    for v in verts:
        pts.InsertNextPoint(*v)
    lines = vtk.vtkCellArray()
    for q in quads:
        for a, b in ((0, 1), (1, 2), (2, 3), (3, 0)):
            lines.InsertNextCell(2)
            lines.InsertCellPoint(int(q[a]))
            lines.InsertCellPoint(int(q[b]))
    edge_poly = vtk.vtkPolyData()
    edge_poly.SetPoints(pts)
    edge_poly.SetLines(lines)
    edge_mapper = vtk.vtkPolyDataMapper()
    edge_mapper.SetInputData(edge_poly)
    edge_mapper.ScalarVisibilityOff()
    edges = vtk.vtkActor()
    edges.SetMapper(edge_mapper)
    edges.GetProperty().SetColor(0.3, 0.3, 0.3)
    edges.GetProperty().SetLineWidth(2.0)
    edges.GetProperty().LightingOff()
    actors.append(edges)
    return actors


def _outline_actor(bounds):
    import vtk

    src = vtk.vtkOutlineSource()
    src.SetBounds(bounds[0][0], bounds[1][0], bounds[0][1], bounds[1][1], bounds[0][2], bounds[1][2])
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputConnection(src.GetOutputPort())
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    actor.GetProperty().SetColor(0.6, 0.6, 0.6)
    actor.GetProperty().SetLineWidth(1.0)
    return actor


def _place_camera(camera, view, bounds, aspect):
    direction, up, parallel, _ = VIEWS[view]
    d = np.asarray(direction, dtype=np.float64)
    d /= np.linalg.norm(d)
    up = np.asarray(up, dtype=np.float64)
    centre = 0.5 * (bounds[0] + bounds[1])
    extent = bounds[1] - bounds[0]
    radius = 0.5 * float(np.linalg.norm(extent))
    camera.SetFocalPoint(*centre)
    camera.SetViewUp(*up)
    if parallel:
        camera.ParallelProjectionOn()
        right = np.cross(-d, up)
        width = float(np.abs(extent) @ np.abs(right))
        height = float(np.abs(extent) @ np.abs(up))
        camera.SetParallelScale(0.5 * 1.08 * max(height, width / aspect))
        camera.SetPosition(*(centre + d * 4.0 * radius))
    else:
        camera.ParallelProjectionOff()
        angle = 30.0
        camera.SetViewAngle(angle)
        dist = 1.05 * radius / math.sin(math.radians(angle / 2.0))
        camera.SetPosition(*(centre + d * dist))
    camera.SetClippingRange(1e-3 * radius, 20.0 * radius)


def render(scene, view="perspective", *, size=(800, 800), colours=None):
    """Draw a scene off-screen from one view.

    Parameters
    ----------
    scene : Scene
    view : str
        A key of :data:`VIEWS`: ``"perspective"``, ``"yz"`` or ``"xz"``.
    size : (int, int)
        Width and height of the image, pixels (16 to 4096).
    colours : dict {original id: (r, g, b)} or None
        Colours in [0, 1] instead of :func:`idem_yade.results.palette.grain_colour`'s.

    Returns
    -------
    Rendered

    Raises
    ------
    RenderUnavailable
        No X display and no Xvfb (see the module's notes).
    """
    if view not in VIEWS:
        raise ValueError(f"view must be one of {sorted(VIEWS)}, got {view!r}")
    width, height = (int(v) for v in size)
    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        raise ValueError(f"size must be two integers in [16, 4096] pixels, got {size!r}")
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a Scene, got {type(scene).__name__}")
    bounds = scene.bounds()
    if not np.all(np.isfinite(bounds)) or np.any(bounds[1] < bounds[0]):
        raise ValueError(f"scene bounds must be finite with max >= min, got {bounds.tolist()}")
    with _Display.session():
        import vtk
        from vtk.util import numpy_support as nps

        ren = vtk.vtkRenderer()
        ren.SetBackground(*_BACKGROUND)
        actor = _grain_actor(scene, colours)
        if actor is not None:
            ren.AddActor(actor)
        for a in _wall_actors(scene):
            ren.AddActor(a)
        if scene.box is not None:
            ren.AddActor(_outline_actor(bounds))
        light_kit = vtk.vtkLightKit()
        light_kit.AddLightsToRenderer(ren)
        win = vtk.vtkRenderWindow()
        win.SetOffScreenRendering(1)
        win.SetSize(width, height)
        win.AddRenderer(ren)
        camera = ren.GetActiveCamera()
        _place_camera(camera, view, bounds, width / height)
        win.Render()
        grab = vtk.vtkWindowToImageFilter()
        grab.SetInput(win)
        grab.SetInputBufferTypeToRGB()
        grab.ReadFrontBufferOff()
        grab.Update()
        img = grab.GetOutput()
        w, h, _ = img.GetDimensions()
        rgb = nps.vtk_to_numpy(img.GetPointData().GetScalars()).reshape(h, w, -1)[::-1, :, :3].copy()
        m = camera.GetCompositeProjectionTransformMatrix(width / height, -1.0, 1.0)
        matrix = np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])
        win.Finalize()
        del grab, win, ren
    return Rendered(image=rgb, view=view, matrix=matrix)


def write_png(rendered, path):
    """Write a :class:`Rendered` image (or an (H, W, 3) uint8 array) as a PNG; returns the Path."""
    from matplotlib.image import imsave

    img = rendered.image if isinstance(rendered, Rendered) else np.asarray(rendered)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imsave(path, img)
    return path


# ---------------------------------------------------------------------------
# a run's renderings
# ---------------------------------------------------------------------------

def _frames(out_dir):
    """[(time, path)] of a run's VTK series, in time order; empty without one."""
    pvd = Path(out_dir) / "vtk" / "grains.pvd"
    if not pvd.is_file():
        return []
    root = ET.parse(pvd).getroot()
    frames = [(float(d.get("timestep")), pvd.parent / d.get("file")) for d in root.iter("DataSet")]
    return sorted((t, p) for t, p in frames if p.is_file())


def _choose(frames, run):
    """{name: (time, path)} of the frames to draw: the first, the first after the first breakage, the last."""
    chosen = {"start": frames[0]}
    ev = run.events
    if ev and ev["time"].size:
        t_break = float(np.min(ev["time"]))
        dt = float(run.params.get("dt", 0.0) or 0.0)
        after = [f for f in frames if f[0] > t_break + 0.5 * dt]
        if after:
            chosen["first_fracture"] = after[0]
    if len(frames) > 1:
        chosen["end"] = frames[-1]
    return chosen


#: Above this many original grains (a pack) the legend names no grain, only the fracture faces.
LEGEND_GRAINS = 12


def _legend_handles(scene):
    from matplotlib.patches import Patch

    originals = sorted({s.original_id for s in scene.surfaces})
    handles = ([Patch(facecolor=grain_colour(o), label=f"grain {o}") for o in originals]
               if len(originals) <= LEGEND_GRAINS else [])
    if any(s.fracture.any() for s in scene.surfaces):
        handles.append(Patch(facecolor=tuple(FRACTURE_SHADE * c for c in grain_colour(originals[0])),
                             label="fracture faces (darker)"))
    return handles


def render_run(out_dir, *, size=640, which=RENDER_STEPS):
    """Write ``<out_dir>/plots/render_<name>.png`` from a run's VTK series.

    Each PNG shows one frame in the perspective view and the YZ and XZ side views
    (Figs. 12-14), grains coloured by their original grain and fracture faces darker.

    Parameters
    ----------
    out_dir : str or Path
        A run's output directory (``timeseries.h5`` and ``vtk/grains.pvd``).
    size : int
        Pixels per side of each view (64 to 2048).
    which : sequence of str
        Among :data:`RENDER_STEPS`: ``"start"`` (the first frame), ``"first_fracture"``
        (the first frame after the first breakage event; none without breakage),
        ``"end"`` (the last frame).

    Returns
    -------
    list of Path
        The PNGs written; empty when the run wrote no VTK frames.

    Raises
    ------
    RenderUnavailable
        No X display and no Xvfb.
    """
    from matplotlib.figure import Figure

    bad = [w for w in which if w not in RENDER_STEPS]
    if bad:
        raise ValueError(f"which must be among {RENDER_STEPS}, got {bad}")
    size = int(size)
    if not 64 <= size <= 2048:
        raise ValueError(f"size must be in [64, 2048] pixels, got {size!r}")
    run = _an.load_run(out_dir)
    frames = _frames(out_dir)
    if not frames:
        log.info("%s has no VTK frames (vtk_every=None?): no renderings", out_dir)
        return []
    box = run.params.get("domain")
    box = np.asarray(box, dtype=np.float64) if box is not None else None
    s = run.series
    written = []
    with _Display.session():
        for name, (t, path) in _choose(frames, run).items():
            if name not in which:
                continue
            scene = scene_from_vtu(path, box=box)
            if box is None:  # frame every picture of the run alike: the first frame's extent, padded
                b = scene.bounds()
                pad = 0.1 * float(np.max(b[1] - b[0]))
                box = np.array([b[0] - pad, b[1] + pad])
                scene = Scene(scene.surfaces, scene.walls, box)
            images = [render(scene, v, size=(size, size)) for v in VIEWS]
            fig = Figure(figsize=(3 * size / 100.0, size / 100.0 + 1.3), dpi=100, layout="constrained")
            axes = fig.subplots(1, 3)
            for ax, im in zip(axes, images):
                ax.imshow(im.image)
                ax.set_title(VIEWS[im.view][3], fontsize=10)
                ax.set_axis_off()
            k = int(np.argmin(np.abs(s["time"] - t))) if s and s["time"].size else None
            head = {"start": "start", "first_fracture": "first fracture", "end": "end"}[name]
            info = [f"t = {t * 1e6:.4g} µs", f"{len(scene.surfaces)} grains"]
            if k is not None and abs(s["time"][k] - t) <= 1e-12 + 1e-9 * abs(t):
                info.insert(0, f"step {int(s['step'][k]):,}")
                d = s.get("top_displacement")
                if d is not None and np.isfinite(d[k]):
                    info.append(f"top wall {d[k] * 1e3:.4g} mm down")
            fig.suptitle(f"Grains at the {head} ({', '.join(info)}); coloured by original grain\n"
                         f"{caption(run.params)}", fontsize=10)
            handles = _legend_handles(scene)
            if handles:
                fig.legend(handles=handles, loc="lower center", ncol=8, fontsize=9, frameon=False)
            png = Path(out_dir) / "plots" / f"render_{name}.png"
            png.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(png)
            written.append(png)
            log.info("wrote %s", png)
    return written
