"""The native client's renderer on synthetic data, in a real OpenGL context (Xvfb + llvmpipe):
render modes, stress colours, volume textures, selection-buffer picking, screenshots."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_xvfb

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def display():
    require_xvfb()
    from softbody_server.client.xvfb import virtual_display

    with virtual_display() as name:
        yield name


@pytest.fixture
def app(display):  # noqa: ARG001 - needs the display
    from softbody_server.client.app import ClientApp
    from softbody_server.client.sources import StaticSource
    from softbody_server.client.synthetic import block_body

    topology, frame = block_body(8, mesh_vertices=3000)
    client = ClientApp(
        StaticSource(topology, frame), mode="mesh", texture="checker", width=320, height=240
    )
    yield client
    client.close()


def _background_fraction(img: np.ndarray) -> float:
    from softbody_server.client.renderer import BACKGROUND

    bg = np.round(np.array(BACKGROUND[:3]) * 255)
    return float(np.mean(np.all(np.abs(img.astype(int) - bg) <= 2, axis=-1)))


def test_textured_lit_mesh_shows_the_texture_colours(app):
    app.step()
    img = app.screenshot().astype(int)
    assert img.shape == (240, 320, 3)
    assert 0.05 < 1 - _background_fraction(img) < 0.9
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    # the checker's two colours, (230,200,60) yellow and (40,90,200) blue, both appear lit
    yellow = np.count_nonzero((r > 150) & (g > 130) & (b < 90))
    blue = np.count_nonzero((b > 150) & (r < 90))
    assert yellow > 300 and blue > 300
    # the Phong highlight and the shading vary the brightness across the sphere
    assert np.ptp(img[(b > 150) & (r < 90)].sum(axis=1)) > 100

    app.set_texture("none")  # switch at run time: white material, no blue left
    app.step()
    img = app.screenshot().astype(int)
    assert np.count_nonzero((img[..., 2] > 150) & (img[..., 0] < 90)) == 0
    app.set_texture("marble")
    app.renderer.per_pixel = True
    app.step()
    assert 1 - _background_fraction(app.screenshot()) > 0.05


@pytest.mark.parametrize("mode", ["particles", "cubes", "springs"])
def test_lattice_modes_are_stress_coloured_black_to_red(app, mode):
    app.set_mode(mode)
    app.step()
    img = app.screenshot().astype(int)
    body = ~np.all(np.abs(img - img[0, 0]) <= 2, axis=-1)
    assert body.mean() > 0.02
    px = img[body]
    if mode == "cubes":  # grey cell outlines are drawn over the coloured faces
        px = px[np.abs(px[:, 1] - px[:, 2]) < 3]
        px = px[px[:, 1] < 60]
    red_dominant = np.mean(px[:, 0] >= px[:, 1])
    assert red_dominant > 0.9
    assert px[:, 0].max() > 200  # stress 1 at x = 1: full red
    assert np.percentile(px[:, 0], 10) < 120  # stress 0 at x = 0: (near) black


def test_selection_picking_returns_the_particle_under_the_cursor(app):
    app.set_mode("particles")
    app.step()
    positions = app.source.frame.positions
    w, h = app.size
    xy = app.camera.project(positions, w, h)
    app.controls.pick_size = 3.0
    for i in (0, 7, 100, 300, 511):
        app.cursor = tuple(xy[i])
        picked = app.pick()
        assert i in picked
        # everything picked projects inside the pick rectangle (a few pixels of slack)
        assert np.all(np.abs(xy[picked] - xy[i]) <= 3.0)
        # the numpy pre-cull changes nothing: GL selection over every particle agrees
        w, h = app.size
        full = app.renderer.pick(*app.cursor, positions, app.camera, w, h, size=(3, 3), cull=False)
        assert set(full) == set(picked)
    app.cursor = (2.0, 2.0)  # the corner shows only background
    assert len(app.pick()) == 0
    before = app.screenshot()
    app.pick()  # selection mode draws nothing into the colour buffer
    assert np.array_equal(before, app.screenshot())


def test_screenshot_file(app, tmp_path):
    app.step()
    path = app.save_screenshot(tmp_path / "shot.png")
    from PIL import Image

    assert Image.open(path).size == (320, 240)
