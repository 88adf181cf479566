"""Off-screen 3D renderings (idem_yade.results.render): a known scene's pixels, and a run's PNGs.

VTK draws through an X server even off-screen; without a DISPLAY the module starts a
private Xvfb (Debian package xvfb, in debian-packages.txt), so these run headless.
"""

import os

import numpy as np
import pytest

from idem_yade.particles import grains
from idem_yade.particles.particle import ImageParticle
from idem_yade.results import analysis, palette, plots, render
from test_analysis import breakage_run  # a short standalone run with breakages (tests/ is on sys.path)

H = 2.0e-5  # voxel size, m
RED, BLUE = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)


@pytest.fixture(scope="module")
def two_spheres():
    """Two balls of radius 0.2 mm, red (0) and blue (1), centres 0.5 mm apart along x and along y."""
    ball = ImageParticle.from_mask(grains.sphere(20), H, density=2650.0)
    pos = np.array([[-0.25e-3, -0.25e-3, 0.0], [0.25e-3, 0.25e-3, 0.0]])
    scene = render.scene_from_particles([ball, ball], pos, [[1.0, 0, 0, 0]] * 2, original_ids=[0, 1],
                                        box=[[-0.6e-3, -0.6e-3, -0.3e-3], [0.6e-3, 0.6e-3, 0.3e-3]])
    return scene, pos, ball.equivalent_diameter / 2.0


def _png_pixels(path):
    from matplotlib.image import imread

    img = imread(path)
    assert img.dtype == np.float32 and img.shape[2] in (3, 4)
    return np.rint(255.0 * img[:, :, :3]).astype(int)


@pytest.mark.parametrize("view", ["yz", "xz", "perspective"])
def test_two_spheres_have_their_colours_where_they_are(two_spheres, view, tmp_path):
    """Read back from the PNG: red around the red ball's centre, blue around the blue one's, white between."""
    scene, pos, radius = two_spheres
    shot = render.render(scene, view, size=(320, 240), colours={0: RED, 1: BLUE})
    img = _png_pixels(render.write_png(shot, tmp_path / f"{view}.png"))
    assert img.shape == (240, 320, 3)
    centres = shot.pixels(pos)
    # a ball 0.2 mm in radius covers more than 20 pixels around its centre's image: sample a
    # 5 x 5 patch there (lit differently across it, but always of the ball's hue)
    for (col, row), hue in zip(centres, ("red", "blue")):
        patch = img[int(row) - 2:int(row) + 3, int(col) - 2:int(col) + 3].reshape(-1, 3)
        r, g, b = patch[:, 0], patch[:, 1], patch[:, 2]
        if hue == "red":
            assert np.all(r > 120) and np.all(r > 3 * g) and np.all(r > 3 * b), patch
        else:
            assert np.all(b > 120) and np.all(b > 3 * r) and np.all(b > 3 * g), patch
    # the gap between the balls is background (white)
    mid = centres.mean(axis=0)
    assert np.all(img[int(mid[1]), int(mid[0])] > 240)
    if view != "perspective":
        # red on the left of blue (y, resp. x, to the right); orthographic: the centres sit
        # 0.5 mm apart on the image's horizontal, at the same height
        assert centres[0, 0] < centres[1, 0]
        assert abs(centres[0, 1] - centres[1, 1]) < 0.5
        px_per_m = (centres[1, 0] - centres[0, 0]) / 0.5e-3
        # the red disc's horizontal extent through its centre is 2 R (within 2 pixels)
        row = img[int(round(centres[0, 1]))]
        red = np.flatnonzero((row[:, 0] > 100) & (row[:, 0] > 3 * row[:, 2]))
        assert abs((red.max() - red.min() + 1) - 2 * radius * px_per_m) <= 2.0


def test_views_and_bad_input(two_spheres):
    scene, _, _ = two_spheres
    with pytest.raises(ValueError, match="view"):
        render.render(scene, "top")
    with pytest.raises(ValueError, match="size"):
        render.render(scene, size=(8, 8))
    with pytest.raises(ValueError, match="faces index"):
        render.Surface(np.zeros((3, 3)), [[0, 1, 3]], 0, None)


def test_palette_is_matplotlibs_tab10_then_its_light_tab20_colours():
    from matplotlib import colormaps

    for k in range(10):
        assert palette.grain_colour(k) == pytest.approx(colormaps["tab10"](k)[:3], abs=1e-12)
        assert palette.grain_colour(10 + k) == pytest.approx(colormaps["tab20"](2 * k + 1)[:3], abs=1e-12)
    assert palette.grain_colour(23) == palette.grain_colour(3)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="original_id"):
            palette.grain_colour(bad)


def test_no_display_starts_a_private_xvfb(two_spheres, monkeypatch):
    """With DISPLAY unset the rendering still works, and DISPLAY is unset again after it."""
    scene, _, _ = two_spheres
    monkeypatch.delenv("DISPLAY", raising=False)
    shot = render.render(scene, "xz", size=(64, 48))
    assert shot.image.shape == (48, 64, 3) and shot.image.min() < 200
    assert "DISPLAY" not in os.environ


@pytest.fixture(scope="module")
def broken_run(tmp_path_factory):
    return breakage_run(tmp_path_factory.mktemp("render") / "run")


def test_run_renderings_at_start_first_fracture_and_end(broken_run):
    """plot_all writes render_start/first_fracture/end.png; the fracture frame has fracture faces."""
    paths = plots.plot_all(broken_run)
    names = [p.name for p in paths]
    assert names[:len(plots.PLOT_NAMES)] == list(plots.PLOT_NAMES)
    assert names[len(plots.PLOT_NAMES):] == [f"render_{w}.png" for w in render.RENDER_STEPS]
    for p in paths[len(plots.PLOT_NAMES):]:
        img = _png_pixels(p)
        assert img.shape[1] > 2 * img.shape[0]  # three views side by side
        # the three originals' colours are all in the picture
        for o in range(3):
            c = np.rint(255.0 * np.array(palette.grain_colour(o))).astype(int)
            assert np.any(np.all(np.abs(img - c) < 40, axis=2)), (p.name, o)
    # the frame right after the first breakage is in the VTK series, with fracture faces on fragments only
    frames = render._frames(broken_run)
    first_break = float(analysis.load_events(broken_run)["time"].min())
    t, vtu = next(f for f in frames if f[0] > first_break)
    series = analysis.load_timeseries(broken_run)
    assert t - first_break <= 500 * 1e-9 + 1e-15  # at the next output row (output_every = 500 steps)
    scene = render.scene_from_vtu(vtu)
    assert len(scene.surfaces) == 4 and series["grain_count"][0] == 3
    fractured = [s for s in scene.surfaces if s.fracture.any()]
    assert {s.original_id for s in fractured} == {s.original_id for s in scene.surfaces if s.body_id > 2}
    assert all(s.body_id > 2 for s in fractured)
    for s in fractured:  # a half of a split grain: its fracture face is a fair part of its surface
        assert 0.05 < s.fracture.mean() < 0.6


def test_run_without_vtk_frames_has_no_renderings(tmp_path):
    from test_output import fake_run

    fake_run(tmp_path / "run", vtk_every=None)
    assert render.render_run(tmp_path / "run") == []
    with pytest.raises(ValueError, match="which"):
        render.render_run(tmp_path / "run", which=("middle",))
