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


def test_keys_become_commands(display):  # noqa: ARG001 - needs the display
    import glfw

    from softbody_server.client.app import ClientApp
    from softbody_server.client.sources import StaticSource
    from softbody_server.client.synthetic import block_body

    class Recording(StaticSource):
        def __init__(self, *a):
            super().__init__(*a)
            self.calls = []
            self.params = {"stiffness": 400.0, "neighbours": 26}

        def subscribe(self, *, outputs, rate=None):
            self.calls.append(("subscribe", tuple(outputs)))

        def local_force(self, indices, direction, strength):
            self.calls.append(("local_force", np.array(indices), np.array(direction), strength))

        def clear_local_force(self):
            self.calls.append(("clear_local_force",))

        def global_force(self, force):
            self.calls.append(("global_force", np.array(force, float)))

        def cut(self, indices):
            self.calls.append(("cut", np.array(indices)))

        def set_params(self, **changes):
            self.params.update(changes)
            self.calls.append(("set_params", changes))

    source = Recording(*block_body(6, mesh_vertices=500))
    app = ClientApp(source, mode="particles", texture="none", width=320, height=240)
    try:
        app.step()

        def key(k, action=glfw.PRESS):
            app.on_key(app.window, k, 0, action, 0)
            return source.calls[-1] if source.calls else None

        assert key(glfw.KEY_3) == ("subscribe", ("positions", "spring_stress"))
        assert key(glfw.KEY_4) == ("subscribe", ("positions", "mesh"))
        assert key(glfw.KEY_2) == ("subscribe", ("positions", "particle_stress"))
        assert app.mode == "cubes"

        app.step()
        xy = app.camera.project(source.frame.positions, *app.size)
        app.on_cursor(app.window, *xy[100])
        name, idx, direction, strength = key(glfw.KEY_F)
        assert name == "local_force" and 100 in idx and strength == app.controls.strength
        np.testing.assert_allclose(direction, app.camera.view_direction)
        assert key(glfw.KEY_F, glfw.RELEASE) == ("clear_local_force",)
        name, idx, direction, _ = key(glfw.KEY_G)
        np.testing.assert_allclose(direction, -app.camera.view_direction)
        key(glfw.KEY_G, glfw.RELEASE)
        name, idx = key(glfw.KEY_H)
        assert name == "cut" and 100 in idx

        s = app.controls.global_strength  # the global force's own strength, not the push's
        assert s != app.controls.strength
        name, force = key(glfw.KEY_X)
        np.testing.assert_allclose(force, [0.0, -s, 0.0])
        name, force = key(glfw.KEY_X, glfw.RELEASE)
        np.testing.assert_allclose(force, 0.0)
        name, force = key(glfw.KEY_Y)
        np.testing.assert_allclose(force, [0.0, s, 0.0])
        key(glfw.KEY_Y, glfw.RELEASE)
        key(glfw.KEY_E)  # global force on, direction adjustable with the arrows
        name, force = key(glfw.KEY_UP)  # tilt in the YZ plane
        assert force[2] > 0 and force[1] < 0 and force[0] == 0
        name, force = key(glfw.KEY_LEFT)  # turn in the XZ plane
        assert force[0] != 0
        np.testing.assert_allclose(np.linalg.norm(force), s)
        name, force = key(glfw.KEY_PERIOD)  # global strength x1.25, for every viewer
        np.testing.assert_allclose(np.linalg.norm(force), 1.25 * s)
        assert source.params["global_strength"] == pytest.approx(1.25 * s)
        name, force = key(glfw.KEY_COMMA)
        np.testing.assert_allclose(np.linalg.norm(force), s)

        assert key(glfw.KEY_L) == ("set_params", {"stiffness": 500.0})
        assert key(glfw.KEY_N) == ("set_params", {"neighbours": 6})

        distance, target = app.camera.distance, app.camera.target.copy()
        key(glfw.KEY_W)
        app.step(0.1)
        key(glfw.KEY_W, glfw.RELEASE)
        assert app.camera.distance < distance
        key(glfw.KEY_D)
        app.step(0.1)
        key(glfw.KEY_D, glfw.RELEASE)
        assert not np.allclose(app.camera.target, target)

        key(glfw.KEY_T)
        assert app.renderer.texture_name == "checker"
    finally:
        app.close()
