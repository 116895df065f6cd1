"""Shared parameters reach every viewer: protocol 2's ``Params`` message and the browser panel.

A real loop with the browser viewer (viser) and the native endpoint, as ``softbody serve`` runs
them, a real viser websocket client for the browser (:class:`test_views.Browser`) and two real
native clients (``RemoteSource``). A change made in the browser's panel, by one native client or
by the other reaches every native client's ``params`` (what its panel shows) and the browser's
controls; the native clients get the push strength the server set from the body and the
browser's slider range, and push with the shared strength.
"""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from live import viewer_server, wait_for

pytestmark = pytest.mark.slow

TOKEN = "params-token"


@pytest.fixture
def served():
    """``(app, loop, endpoint)``: the 4-cell cube's viewer and a native endpoint on its loop."""
    from softbody_server.server.native import NativeEndpoint

    with viewer_server() as (app, loop):
        endpoint = NativeEndpoint(loop, port=0, token=TOKEN, source="cube").start()
        yield app, loop, endpoint
        endpoint.stop()


def _native(endpoint):
    from softbody_server.client.sources import RemoteSource

    return RemoteSource(f"127.0.0.1:{endpoint.port}", token=TOKEN, outputs=("positions",))


@contextlib.contextmanager
def _client_window(endpoint):
    """``(client, stepped)``: a native client window on ``endpoint`` once the server's Params
    came; ``stepped(predicate)`` steps the client before each check."""
    from conftest import require_xvfb

    from softbody_server.client.app import ClientApp
    from softbody_server.client.xvfb import virtual_display

    require_xvfb()
    with virtual_display():
        client = ClientApp(_native(endpoint), mode="mesh", width=320, height=240)
        try:

            def stepped(predicate):
                return lambda: (client.step(), predicate())[1]

            wait_for(stepped(lambda: client.source.params_received >= 1), what="Params")
            yield client, stepped
        finally:
            client.close()


def test_every_viewer_sees_a_parameter_changed_by_any_other(served):
    from test_views import Browser

    from softbody_server.server.viewer.panel import strength_slider

    app, loop, endpoint = served
    one, two = _native(endpoint), _native(endpoint)
    browser = Browser(app.port)
    try:
        # on connect: the live parameters and the body's push strength with the browser's range
        for client in (one, two):
            wait_for(lambda c=client: c.params_received >= 1, what="the first Params message")
            assert client.push_strength == pytest.approx(app.body_strength())
            assert client.push_max == pytest.approx(strength_slider(app.body_strength())["max"])
            assert client.params["force_strength"] == pytest.approx(app.gui_strength.value)

        # the browser's panel changes the stiffness: both native clients are told
        k = float(app.gui_k.value) * 0.5
        browser.set_value(app.gui_k, k)
        for client in (one, two):
            wait_for(lambda c=client: c.params.get("stiffness") == k, what="the browser's k")

        # one native client changes the damping: the other one and the browser's slider follow
        b = float(loop.params["damping"]) * 2.0
        one.set_params(damping=b)
        wait_for(lambda: two.params.get("damping") == b, what="the other client's damping")
        wait_for(lambda: app.gui_b.value == pytest.approx(b), what="the browser's damping slider")

        # the shared push strength: a native change is what a browser click pushes with
        s = 0.5 * one.push_strength
        two.set_params(force_strength=s)
        wait_for(lambda: one.params.get("force_strength") == s, what="the shared strength")
        wait_for(lambda: app.gui_strength.value == pytest.approx(s), what="the browser's slider")
        assert app._force_strength() == pytest.approx(s)
        assert one.params_received >= 3 and np.isfinite(one.push_strength)
    finally:
        browser.close()
        one.close()
        two.close()


def test_a_native_client_pushes_with_the_shared_body_set_strength(served):
    """The client's push strength is the server's ``force_strength`` (set from the body by the
    viewer), not a fixed 2 N; a change on the client reaches the server, and a change made
    elsewhere (the browser's slider) reaches the client."""
    from softbody_server.runtime import commands

    app, loop, endpoint = served
    with _client_window(endpoint) as (client, stepped):
        body = float(loop.params["force_strength"])
        assert body == pytest.approx(app.body_strength()) and body != 2.0
        assert client.controls.strength == pytest.approx(body)
        client.set_strength(0.25 * body)  # the panel's slider and the + / - keys
        wait_for(lambda: loop.params["force_strength"] == pytest.approx(0.25 * body),
                 what="the server's force_strength")  # fmt: skip
        loop.send(commands.SetParams({"force_strength": 0.5 * body}))  # another viewer
        wait_for(stepped(lambda: client.controls.strength == pytest.approx(0.5 * body)),
                 what="the client's strength to follow")  # fmt: skip


def test_a_native_client_lifts_with_the_shared_global_strength(served):
    """The client's global force (X / Y, E) is the server's ``global_strength`` (set from the
    particle weight by the viewer), not the push strength; the keys , / . change it for every
    viewer (the browser's slider follows), and Y lifts with it."""
    import glfw

    from softbody_server.runtime.wire import body_global_strength

    app, loop, endpoint = served

    def lift() -> float:
        return loop.submit(lambda sim: float(sim.control.global_force[1])).result(5)

    with _client_window(endpoint) as (client, stepped):
        shared = float(loop.params["global_strength"])
        assert shared == pytest.approx(body_global_strength(loop.params))
        assert shared < 0.1 * float(loop.params["force_strength"])
        wait_for(stepped(lambda: client.controls.global_strength == pytest.approx(shared)),
                 what="the client's global strength")  # fmt: skip
        client.on_key(client.window, glfw.KEY_PERIOD, 0, glfw.PRESS, 0)  # x1.25
        wait_for(lambda: loop.params["global_strength"] == pytest.approx(1.25 * shared),
                 what="the server's global_strength")  # fmt: skip
        wait_for(lambda: app.gui_global_strength.value == pytest.approx(1.25 * shared),
                 what="the browser's global force slider")  # fmt: skip
        client.on_key(client.window, glfw.KEY_Y, 0, glfw.PRESS, 0)
        try:
            wait_for(lambda: lift() == pytest.approx(1.25 * shared), what="the lift")
        finally:
            client.on_key(client.window, glfw.KEY_Y, 0, glfw.RELEASE, 0)
        wait_for(lambda: lift() == 0, what="the lift's end")
