"""The native client end to end: a real server (Simulator + SimulationLoop + native endpoint)
started here, the glfw + PyOpenGL client connected to it under Xvfb + Mesa llvmpipe."""

from __future__ import annotations

import numpy as np
import pytest
from live import draw_until as _draw_until
from live import native_client, native_server, wait_for
from live import positions as _server_positions

from softbody_server.errors import UserError

pytestmark = pytest.mark.gl

TOKEN = "gl-test-token"


@pytest.fixture(scope="module")
def server():
    with native_server(6, TOKEN) as (loop, endpoint):  # only the client's forces move it
        yield loop, endpoint


@pytest.fixture
def client(display, server):  # noqa: ARG001 - needs the display
    with native_client(server[1], TOKEN, mode="mesh", texture="checker", width=320,
                       height=240) as app:  # fmt: skip
        yield app


def test_client_renders_the_servers_body_with_texture_colours(client):
    assert _draw_until(client, lambda a: a.source.frame.mesh_vertices is not None)
    img = client.screenshot().astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    yellow = np.count_nonzero((r > 150) & (g > 120) & (b < 100))  # checker (230,200,60)
    blue = np.count_nonzero((b > 130) & (r < 90))  # checker (40,90,200)
    assert yellow > 200 and blue > 200, (yellow, blue)


def _pick_target(app):
    """A particle near the middle of the visible front, its window position."""
    frame = app.source.frame
    alive = np.flatnonzero(app.source.topology.alive)
    xy = app.camera.project(frame.positions, *app.size)
    centre = np.array(app.size, float) / 2
    depth = (frame.positions - app.camera.eye) @ app.camera.view_direction
    near = alive[np.argsort(depth[alive])[: max(1, len(alive) // 4)]]  # front quarter
    i = int(near[np.argmin(np.linalg.norm(xy[near] - centre, axis=1))])
    return i, xy[i]


def test_picking_at_a_particles_screen_position_returns_it(client):
    client.set_mode("particles")
    assert _draw_until(client, lambda a: a.source.frame.particle_stress is not None)
    i, xy = _pick_target(client)
    client.on_cursor(client.window, *xy)
    client.controls.pick_size = 4.0
    assert i in client.pick()


def test_f_pushes_along_the_view_direction_and_h_cuts_on_the_server(client, server):
    import glfw

    loop, _ = server
    client.set_mode("particles")
    assert _draw_until(client, lambda a: a.source.frame.particle_stress is not None)
    i, xy = _pick_target(client)
    client.controls.pick_size = 12.0
    client.controls.strength = 3.0
    client.on_cursor(client.window, *xy)
    before = _server_positions(loop)
    client.on_key(client.window, glfw.KEY_F, 0, glfw.PRESS, 0)
    picked = client.picked.copy()
    assert i in picked
    _draw_until(client, lambda a: False, timeout=0.3)
    client.on_key(client.window, glfw.KEY_F, 0, glfw.RELEASE, 0)
    moved = _server_positions(loop) - before  # the body was at rest (no gravity)
    view = client.camera.view_direction
    along = moved[picked] @ view
    assert np.all(along > 1e-4), along
    mean = moved[picked].mean(axis=0)
    assert mean @ view > 0.8 * np.linalg.norm(mean)  # within ~37° of the view direction

    # H cuts what is under the cursor out of the body on the server
    version = client.source.topology.version
    client.on_key(client.window, glfw.KEY_H, 0, glfw.PRESS, 0)
    client.on_key(client.window, glfw.KEY_H, 0, glfw.RELEASE, 0)
    cut = client.picked.copy()
    assert len(cut)
    wait_for(
        lambda: not loop.submit(lambda sim: np.array(sim.alive)[cut].any()).result(30),
        what="the cut to reach the server",
    )
    assert _draw_until(client, lambda a: a.source.topology.version != version, 5)
    assert not client.source.topology.alive[cut].any()
    assert not np.isin(client.renderer._alive_indices, cut).any()


def test_right_drag_grabs_particles_and_pulls_them_to_the_cursor(client, server):
    import glfw

    loop, _ = server
    client.set_mode("particles")
    assert _draw_until(client, lambda a: a.source.frame.particle_stress is not None)
    i, xy = _pick_target(client)
    client.controls.pick_size = 12.0
    client.on_cursor(client.window, *xy)
    before = _server_positions(loop)
    client.on_mouse_button(client.window, glfw.MOUSE_BUTTON_RIGHT, glfw.PRESS, 0)
    assert client.grabbed is not None
    idx, depth = client.grabbed
    assert i in idx
    # The cursor's point at the grabbed depth is the grabbed particles' centre, on screen.
    centre = client.source.frame.positions[idx].mean(axis=0)
    on_screen = client.camera.project(np.array([client.cursor_point(depth), centre]), *client.size)
    np.testing.assert_allclose(on_screen[0], on_screen[1], atol=6.0)  # half the pick square
    client.on_cursor(client.window, xy[0], xy[1] - 40)  # drag up by 40 pixels
    target = client.cursor_point(depth)
    assert target[1] > centre[1]
    _draw_until(client, lambda a: False, timeout=1.5)  # one Grab message per drawn frame
    held = loop.submit(lambda sim: sim.control.local_idx.copy()).result(5)
    np.testing.assert_array_equal(np.sort(held), np.sort(idx))
    moved = (_server_positions(loop) - before)[idx].mean(axis=0)
    pull = target - centre
    assert moved @ pull > 0.3 * (pull @ pull), (moved, pull)  # towards the cursor
    client.on_mouse_button(client.window, glfw.MOUSE_BUTTON_RIGHT, glfw.RELEASE, 0)
    assert client.grabbed is None
    wait_for(
        lambda: not loop.submit(lambda sim: sim.control.local_idx.size).result(30),
        what="the grab to be released on the server",
    )


@pytest.mark.parametrize(
    ("token", "version", "reason"),
    [("wrong", None, "wrong or missing token"), (TOKEN, 99, "protocol version 99")],
)
def test_client_refused_with_the_servers_reason_while_the_server_steps(
    server, token, version, reason
):
    from softbody_server.client.sources import RemoteSource

    loop, endpoint = server
    steps = loop._steps
    kw = {} if version is None else {"protocol_version": version}
    with pytest.raises(UserError, match=reason):
        RemoteSource(f"127.0.0.1:{endpoint.port}", token=token, **kw)
    wait_for(lambda: loop._steps > steps, what="the server stepping on")


def test_cli_screenshot_from_a_server_and_in_local_mode(display, server, tmp_path):  # noqa: ARG001
    from PIL import Image

    from softbody_server.cli import main
    from softbody_server.client.renderer import BACKGROUND

    _, endpoint = server
    bg = np.round(np.array(BACKGROUND[:3]) * 255)
    for name, where in (
        ("remote", ["--connect", f"127.0.0.1:{endpoint.port}", "--token", TOKEN]),
        ("local", ["--local", "cube", "--resolution", "4", "--mode", "springs"]),
    ):
        path = tmp_path / f"{name}.png"
        argv = ["client", *where, "--screenshot", str(path), "--frames", "3", "--size", "200x150"]
        assert main(argv) == 0
        img = np.asarray(Image.open(path).convert("RGB")).astype(int)
        assert img.shape == (150, 200, 3)
        body = np.any(np.abs(img - bg) > 2, axis=-1).mean()
        assert 0.02 < body < 0.95, (name, body)
