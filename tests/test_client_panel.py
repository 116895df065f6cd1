"""The native client's Dear ImGui panel against a real server (Simulator + SimulationLoop +
native endpoint), drawn under Xvfb + Mesa llvmpipe: the panel shows beside the view, and mouse
events on its controls (delivered through the same glfw callbacks a user's mouse reaches)
change the server's parameters through the protocol."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from live import draw_until as _draw_until
from live import native_client, native_server, wait_for

pytestmark = pytest.mark.gl

TOKEN = "panel-test-token"


@pytest.fixture(scope="module")
def server():
    with native_server(5, TOKEN) as (loop, endpoint):
        yield loop, endpoint


@pytest.fixture
def client(display, server):  # noqa: ARG001 - needs the display
    with native_client(server[1], TOKEN, mode="mesh", texture="checker", width=900, height=700,
                       panel=True) as app:  # fmt: skip
        yield app


def _frames(app, n=3):
    for _ in range(n):
        app.step()
        app.present()


def _click(app, x, y, *, to=None):
    """Move there, press the left button, (drag to ``to``), release; frames in between, as a
    user's mouse would deliver them."""
    import glfw

    panel, w = app.panel, app.window
    panel.on_cursor(w, x, y)
    _frames(app, 2)
    panel.on_mouse_button(w, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
    _frames(app, 2)
    if to is not None:
        for t in np.linspace(0, 1, 5)[1:]:
            panel.on_cursor(w, x + t * (to[0] - x), y + t * (to[1] - y))
            _frames(app, 1)
    panel.on_mouse_button(w, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
    _frames(app, 2)


def _scroll_to(app, name):
    """Scroll the panel with the mouse wheel until control ``name`` is inside the window."""
    import glfw

    _, wh = glfw.get_window_size(app.window)
    x0, y0, x1, y1 = app.panel.rects[name]
    app.panel.on_cursor(app.window, x1 - 5, wh / 2)
    for _ in range(40):
        x0, y0, x1, y1 = app.panel.rects[name]
        if 20 < y0 and y1 < wh - 20:
            return x0, y0, x1, y1
        app.panel.on_scroll(app.window, 0.0, -1.0 if y1 >= wh - 20 else 1.0)
        _frames(app, 2)
    raise AssertionError(f"could not scroll {name} into view: {app.panel.rects[name]}")


def test_the_panel_shows_beside_the_view(client):
    from softbody_server.client.panel import PANEL_BACKGROUND
    from softbody_server.client.renderer import BACKGROUND

    assert _draw_until(client, lambda a: a.source.frame.mesh_vertices is not None)
    _frames(client, 3)
    img = client.screenshot().astype(int)
    vw, _ = client.view_size
    w, h = client.size
    assert img.shape == (h, w, 3) and 0 < vw < w
    panel, view = img[:, vw + 2 :], img[:, : vw - 2]
    bg = np.round(np.array(BACKGROUND[:3]) * 255)
    pbg = np.round(np.array(PANEL_BACKGROUND) * 255)

    def fraction(px, colour):
        return float(np.mean(np.all(np.abs(px - colour) <= 3, axis=-1)))

    # the panel: its own background, light text on it, none of the view's background
    assert fraction(panel, pbg) > 0.4, fraction(panel, pbg)
    assert np.count_nonzero(panel.sum(axis=-1) > 3 * 180) > 500  # text and slider labels
    assert fraction(panel, bg) < 0.01
    # the view: the body on the view's background, no panel colour
    assert fraction(view, bg) > 0.5
    assert 1 - fraction(view, bg) > 0.02
    assert fraction(view, pbg) < 0.001
    # the body is framed in the view's centre, not the window's
    body = np.argwhere(np.any(np.abs(view - bg) > 3, axis=-1))
    assert abs(body[:, 1].mean() - vw / 2) < 0.15 * vw


def test_a_slider_and_a_checkbox_change_the_servers_parameters(client, server):
    loop, _ = server
    assert _draw_until(client, lambda a: a.source.frame is not None)
    _frames(client, 3)
    before = float(loop.params["stiffness"])
    x0, y0, x1, y1 = _scroll_to(client, "stiffness")
    # press on the slider's left end, drag to its right end: the value follows the mouse
    _click(client, x0 + 4, (y0 + y1) / 2, to=(x1 - 4, (y0 + y1) / 2))
    sent = float(client.source.params["stiffness"])
    assert sent > 5 * before, (before, sent)
    # up to 60 s: on a fresh checkout the new k makes `auto` switch to vbd, whose kernels
    # compile on first use (numba, tens of seconds); the value itself is checked exactly
    wait_for(lambda: float(loop.params["stiffness"]) == pytest.approx(sent), 60, "stiffness")
    assert loop.submit(lambda sim: sim.params.stiffness).result(60) == pytest.approx(sent)
    # the checkbox: inversion recovery switched on the server, and back (60 s again: the
    # volume term's kernels for the integrator in use also compile on first use)
    was = bool(loop.params["volume"])
    x0, y0, x1, y1 = _scroll_to(client, "volume")
    _click(client, x0 + 6, (y0 + y1) / 2)
    wait_for(lambda: bool(loop.params["volume"]) is not was, 60, "volume switched")
    assert client.source.params["volume"] is not was
    _click(client, x0 + 6, (y0 + y1) / 2)
    wait_for(lambda: bool(loop.params["volume"]) is was, 60, "volume back")
    # put the stiffness back (the module's server is shared)
    client.source.set_params(stiffness=before)
    wait_for(lambda: float(loop.params["stiffness"]) == pytest.approx(before), 60, "reset")


def test_the_panel_takes_its_mouse_events_and_the_view_keeps_its_own(client):
    assert _draw_until(client, lambda a: a.source.frame is not None)
    _frames(client, 2)
    cam = client.camera
    vw, h = client.view_size

    def state():
        return np.array([cam.yaw, cam.pitch, cam.distance])

    start = state()

    # a drag across the panel's empty area moves no camera
    x0, y0, x1, y1 = client.panel.rects["stats"]
    _click(client, x1 - 10, y0 - 40, to=(x1 - 120, y0 - 20))
    assert np.allclose(state(), start)
    # the same drag over the view orbits the camera
    _click(client, vw / 2, h / 2, to=(vw / 2 - 110, h / 2 + 20))
    assert not np.allclose(state(), start)
    # a drag begun on the view stays the view's when it crosses into the panel
    yaw = cam.yaw
    _click(client, vw - 40, h / 2, to=(vw + 150, h / 2))
    assert cam.yaw == pytest.approx(yaw - 190 * 0.01, abs=1e-6)  # Camera.orbit: 0.01 rad/px
    # the render-mode control is the panel's: open the combo, pick the second entry
    x0, y0, x1, y1 = client.panel.rects["mode"]
    _click(client, (x0 + x1) / 2, (y0 + y1) / 2)
    _click(client, (x0 + x1) / 2, y1 + 1.5 * (y1 - y0))
    assert client.mode == "cubes", client.mode


def test_cli_screenshot_shows_the_panel_unless_told_not_to(display, tmp_path):  # noqa: ARG001
    from PIL import Image

    from softbody_server.cli import main
    from softbody_server.client.panel import PANEL_BACKGROUND, PANEL_WIDTH

    pbg = np.round(np.array(PANEL_BACKGROUND) * 255)
    shares = {}
    for flag in ([], ["--no-panel"]):
        path = tmp_path / f"shot{len(flag)}.png"
        argv = ["client", "--local", "cube", "--resolution", "4", "--screenshot", str(path),
                "--frames", "3", "--size", "800x500", *flag]  # fmt: skip
        assert main(argv) == 0
        img = np.asarray(Image.open(path).convert("RGB")).astype(int)
        assert img.shape == (500, 800, 3)
        right = img[:, 800 - PANEL_WIDTH + 2 :]
        shares[bool(flag)] = float(np.mean(np.all(np.abs(right - pbg) <= 3, axis=-1)))
    assert shares[False] > 0.4 and shares[True] < 0.001, shares


def test_client_without_imgui_is_one_line():
    import subprocess
    import sys

    code = (
        "import sys\n"
        "sys.modules['imgui_bundle'] = None\n"
        "from softbody_server.cli import main\n"
        "raise SystemExit(main(['client', '--local', 'cube', '--frames', '1']))\n"
    )
    root = Path(__file__).resolve().parent.parent
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=root
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "softbody: error: softbody client needs imgui_bundle (not installed): "
        "pip install 'softbody_server[client]', or run it with --no-panel"
    ]


def test_f1_hides_and_shows_the_panel_and_keys_still_reach_the_client(client):
    import glfw

    assert _draw_until(client, lambda a: a.source.frame is not None)
    w, _ = client.size
    assert client.view_size[0] < w
    client.panel.on_key(client.window, glfw.KEY_F1, 0, glfw.PRESS, 0)
    client.panel.on_key(client.window, glfw.KEY_F1, 0, glfw.RELEASE, 0)
    _frames(client, 2)
    assert client.view_size[0] == w  # the view takes the whole window
    from softbody_server.client.panel import PANEL_BACKGROUND

    img = client.screenshot().astype(int)
    pbg = np.round(np.array(PANEL_BACKGROUND) * 255)
    assert np.mean(np.all(np.abs(img - pbg) <= 3, axis=-1)) < 0.001
    client.panel.on_key(client.window, glfw.KEY_F1, 0, glfw.PRESS, 0)
    _frames(client, 2)
    assert client.view_size[0] < w
    # a key the panel does not want goes to the client: 2 = cubes
    client.panel.on_key(client.window, glfw.KEY_2, 0, glfw.PRESS, 0)
    client.panel.on_key(client.window, glfw.KEY_2, 0, glfw.RELEASE, 0)
    assert client.mode == "cubes"


def test_a_refused_change_shows_the_servers_value_again(display):  # noqa: ARG001
    from softbody_server.physics.simulator import Simulator
    from softbody_server.runtime.loop import ClientLimits, SimulationLoop
    from softbody_server.server.native import NativeEndpoint

    sim = Simulator.from_mesh("cube", resolution=4)
    loop = SimulationLoop(sim, log_every=0, limits=ClientLimits(max_substeps=10)).start()
    endpoint = NativeEndpoint(loop, port=0, token=TOKEN, source="cube")
    endpoint.start()
    try:
        with native_client(endpoint, TOKEN, mode="mesh", width=900, height=700, panel=True) as app:
            assert _draw_until(app, lambda a: a.source.frame is not None)
            before = app.source.params["substeps"]
            app.panel.send("substeps", 50)  # what the substeps slider sends
            assert app.source.params["substeps"] == 50
            assert _draw_until(app, lambda a: a.source.params["substeps"] == before, 10)
            assert "over this server's limit of 10" in app.last_notice
            assert loop.params["substeps"] == before
    finally:
        endpoint.stop()
        loop.stop()
