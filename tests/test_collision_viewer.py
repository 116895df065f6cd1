"""Collision scenes in the browser viewer (issue 10): obstacles drawn and moving, every body of a
multi-body scene picked, pushed, pulled and cut, per-body particle counts in the stats.

A real Simulator behind a real viser server; the client is a raw websocket speaking viser's
protocol (as in ``test_server_app``), recording what the server sends it.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest
from live import CAMERA, ViserClient, native_client, positions, viewer_server, wait_for

from softbody_server.runtime import commands

#: [s] a command waits for the step in progress, which on a cold numba cache may be the
#: compile of the scene's kernel variant (over 10 s with the machine's other jobs running)
COMMAND_S = 60


class Recorder(ViserClient):
    """A viser client (:class:`live.ViserClient`) that keeps every scene message naming an
    obstacle node."""

    camera = {**CAMERA, "position": (0.0, 1.0, 3.0), "look_at": (0.0, 0.5, 0.0)}

    def __init__(self, port: int):
        self.obstacle_messages: list[dict] = []
        super().__init__(port)

    def on_messages(self, messages: list[dict]) -> None:
        for m in messages:
            if str(m.get("name", "")).startswith("/obstacles/"):
                self.obstacle_messages.append(m)

    def positions_sent(self, name: str) -> list[tuple]:
        """Every position the server sent for node ``name`` (creation and updates)."""
        out = []
        for m in self.obstacle_messages:
            if m.get("name") != name:
                continue
            if m.get("type") == "SetPositionMessage":
                out.append(tuple(m["position"]))
            props = m.get("props") or {}
            if "position" in props:
                out.append(tuple(props["position"]))
        return out


@contextmanager
def scene_viewer(name: str):
    with viewer_server(f"{name}.toml", resolution=8) as (app, loop):
        client = Recorder(app.port)
        try:
            yield app, loop, client
        finally:
            client.close()


def test_press_box_is_drawn_and_moves_with_the_frames():
    """The press scene's box: one mesh node whose vertices are the box's corners, moved by the
    frames to the box's simulated displacement (velocity -0.25 m/s from 0.5 s to 2 s)."""
    with scene_viewer("press") as (app, loop, client):
        wait_for(lambda: app.obstacle_nodes.handles, what="obstacle node")
        (handle,) = app.obstacle_nodes.handles
        assert handle.name == "/obstacles/0"
        v = np.asarray(handle.vertices)
        np.testing.assert_allclose(v.min(0), [-0.5, 0.75, -0.5], atol=1e-6)
        np.testing.assert_allclose(v.max(0), [0.5, 0.95, 0.5], atol=1e-6)
        wait_for(lambda: loop.stats.sim_time > 1.2, timeout=60, what="the press moving")
        frame = app._frame
        expected = -0.25 * (min(frame.sim_time, 2.0) - 0.5)
        wait_for(
            lambda: abs(app.obstacle_nodes.positions()[0][1] - expected) < 0.1,
            what="the node following the frames",
        )
        # the browser received the moving positions, going down
        wait_for(lambda: len(client.positions_sent("/obstacles/0")) > 5, what="positions sent")
        ys = [p[1] for p in client.positions_sent("/obstacles/0")]
        assert min(ys) < -0.1 and all(b <= a + 1e-7 for a, b in zip(ys, ys[1:], strict=False))
        # the bunny under it stays below the box's underside (the obstacle acts as drawn)
        low = np.asarray(handle.vertices)[:, 1].min() + app.obstacle_nodes.positions()[0][1]
        assert positions(loop)[:, 1].max() < low + 0.02


def test_drape_sphere_is_drawn_where_the_physics_has_it():
    with scene_viewer("drape") as (app, loop, client):
        wait_for(lambda: app.obstacle_nodes.handles, what="obstacle node")
        v = np.asarray(app.obstacle_nodes.handles[0].vertices, np.float64)
        np.testing.assert_allclose(np.linalg.norm(v - [0.0, 0.4, 0.0], axis=1), 0.3, atol=1e-6)
        wait_for(lambda: client.obstacle_messages, what="the sphere reaching the browser")


def _body_ranges(loop) -> list[tuple[int, int]]:
    return loop.submit(
        lambda sim: [
            (p.particle_start, p.particle_start + p.particle_count) for p in sim.model.parts
        ]
    ).result(COMMAND_S)


@pytest.mark.parametrize("tool", ["push", "pull", "cut"])
def test_every_body_of_the_pile_is_picked_pushed_pulled_and_cut(tool):
    """A horizontal ray at each body's height selects only that body's particles; push and
    pull dent that body where clicked (gravity off, bodies still apart), a cut removes particles
    from it alone (the others not touched yet stay still); the stats table shows the particles
    per body."""
    with scene_viewer("pile") as (app, loop, client):
        loop.send(commands.SetParams({"gravity": np.zeros(3)})).result(COMMAND_S)
        loop.send(commands.Reset()).result(COMMAND_S)  # at rest where the scene put the bodies
        wait_for(lambda: app._frame is not None and app._frame.positions is not None)
        ranges = _body_ranges(loop)
        assert len(ranges) == 4
        counts = list(loop.topology.body_particles)
        assert counts == [b - a for a, b in ranges]
        wait_for(
            lambda: (
                f"| particles per body | {' / '.join(map(str, counts))} |" in app.gui_stats.content
            ),
            what="per-body counts in the stats",
        )
        app.gui_radius.value = 0.12
        for b, (p0, p1) in enumerate(ranges):
            x = positions(loop)
            centre = x[p0:p1].mean(axis=0)
            before = x.copy()
            indices = app.apply_ray(centre + [0.0, 0.0, 5.0], [0.0, 0.0, -1.0], tool=tool)
            assert len(indices) > 0, f"body {b}: nothing picked"
            assert np.all((indices >= p0) & (indices < p1)), f"body {b}: another body picked"
            if tool == "cut":
                n = counts[b]
                wait_for(lambda b=b, n=n: loop.topology.body_particles[b] < n, what=f"cut {b}")
                now = list(loop.topology.body_particles)
                assert now[:b] + now[b + 1 :] == counts[:b] + counts[b + 1 :]
                counts = now
                continue
            sign = -1.0 if tool == "push" else 1.0  # push: along the ray (-z)
            z0 = before[indices, 2]

            def moved_along(s=sign, idx=indices, z0=z0):  # a click dents (it is balanced)
                return s * (positions(loop)[idx, 2] - z0).mean() > 0.005

            wait_for(moved_along, what=f"body {b} {tool}ed")
            app.release()
            moved = positions(loop) - before
            # the bodies not touched yet have not moved (those pushed before drift on)
            assert np.abs(moved[p1:]).max(initial=0.0) < 1e-3


def test_a_click_through_an_obstacle_does_not_pick_the_body_behind_it():
    """The drape scene at rest (gravity off): the sheet lies above the sphere. A ray from
    below through the sphere's centre hits the sphere first and picks nothing; the same ray
    beside the sphere, and a ray from above through the centre, pick the sheet. The pure
    function agrees: the first hit is the drawn sphere's lower side (0.1 m up)."""
    from softbody_server.server.viewer.picking import ray_obstacles

    with scene_viewer("drape") as (app, loop, client):
        loop.send(commands.SetParams({"gravity": np.zeros(3)})).result(COMMAND_S)
        loop.send(commands.Reset()).result(COMMAND_S)
        wait_for(lambda: app._frame is not None and app._frame.positions is not None)
        topo = app._frame.topology
        t = ray_obstacles(topo.obstacle_vertices, topo.obstacle_faces, [0, -1, 0], [0, 2, 0])
        assert t == pytest.approx(1.1, abs=0.01)  # tessellated: the vertices at r = 0.3
        app.gui_radius.value = 0.1
        assert len(app.apply_ray([0.0, -1.0, 0.0], [0.0, 1.0, 0.0], tool="cut")) == 0
        assert app.last_pick[2] is None
        beside = app.apply_ray([0.45, -1.0, 0.0], [0.0, 1.0, 0.0], tool="push")
        assert len(beside) > 0
        above = app.apply_ray([0.0, 3.0, 0.0], [0.0, -1.0, 0.0], tool="push")
        assert len(above) > 0 and np.asarray(app.last_pick[2])[1] > 0.75
        app.release()


# ------------------------------------------------------------------ the native client
@contextmanager
def scene_native_client(name: str):
    """A bundled scene's real simulator behind the native endpoint, and a native client
    (:func:`live.native_client`, 320 x 240, particles) on the test's display; the loop started
    once the client is connected, so it sees the frames from t = 0."""
    from softbody_server.runtime.builder import default_builder, warm_up
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.native import NativeEndpoint

    sim = default_builder(name)
    warm_up(sim)
    loop = SimulationLoop(sim, log_every=0)
    endpoint = NativeEndpoint(loop, port=0, token="t", source=f"{name}.toml")
    endpoint.start()
    try:
        with native_client(endpoint, "t", mode="particles", width=320, height=240) as app:
            loop.start()
            yield app, loop
    finally:
        endpoint.stop()
        loop.stop()


@pytest.mark.gl
def test_native_client_draws_the_press_moving_down(display):  # noqa: ARG001 - needs the display
    """The press over the native protocol: the topology carries the box's surface, the frames
    its offset; the client's screenshots show the box (its slate blue) and it lower later."""
    with scene_native_client("press") as (app, loop):

        def shot_at(t: float):
            for _ in range(3000):
                app.step()  # takes the newest frame and draws it
                frame = app.source.frame
                if frame is not None and frame.time >= t:
                    break
                app.present()
            else:
                raise AssertionError(f"the client never drew t = {t}")
            topo = app.source.topology
            assert topo.obstacle_vertices is not None and len(topo.obstacle_faces) == 12
            img = app.screenshot().astype(int)
            r, g, b = img[..., 0], img[..., 1], img[..., 2]
            box = (b - r > 40) & (b - g > 10) & (b > 80)  # slate blue, lit or shaded
            assert box.sum() > 200, box.sum()
            rows = np.flatnonzero(box.any(axis=1))
            return frame, rows.max()  # the box's lowest row on screen

        frame0, low0 = shot_at(0.3)  # before the press starts (0.5 s)
        np.testing.assert_allclose(frame0.obstacle_offsets, 0.0)
        frame1, low1 = shot_at(1.5)
        np.testing.assert_allclose(
            frame1.obstacle_offsets[0], [0.0, -0.25 * (frame1.time - 0.5), 0.0], atol=0.01
        )
        assert low1 > low0 + 5  # drawn lower: the box came down 0.25 m


@pytest.mark.gl
def test_native_pick_through_the_sphere_selects_nothing_behind_it(display):  # noqa: ARG001
    """The drape scene at rest (gravity off) in the native client, seen from below: at the
    sphere's centre the pick rectangle covers sheet particles (projected), but they lie behind
    the sphere and none is picked; beside the sphere the sheet is picked."""
    import math

    with scene_native_client("drape") as (app, loop):
        loop.send(commands.SetParams({"gravity": np.zeros(3)})).result(COMMAND_S)
        loop.send(commands.Reset()).result(COMMAND_S)
        for _ in range(3000):
            if app.step() and len(app.source.topology.obstacle_faces):
                break
            app.present()
        cam = app.camera
        cam.target = np.array([0.0, 0.4, 0.0])
        cam.pitch, cam.yaw, cam.distance = math.radians(-80.0), 0.0, 2.5
        app.step()  # drawn from below: the renderer has the sphere where the frame has it
        w, h = app.view_size
        x = np.asarray(app.source.frame.positions, np.float64)
        sheet = np.flatnonzero(np.asarray(app.source.topology.alive, bool))

        def pick_at(point):
            px, py = cam.project(np.asarray([point], np.float64), w, h)[0]
            xy = cam.project(x[sheet], w, h)
            under = np.all(np.abs(xy - (px, py)) <= 8.0, axis=1).sum()
            return app.renderer.pick(px, py, x, cam, w, h, size=(16.0, 16.0)), under

        behind, under = pick_at([0.0, 0.83, 0.0])
        assert under > 0  # sheet particles are under the cursor...
        assert len(behind) == 0  # ...but the sphere hides them
        beside, under = pick_at([0.5, 0.83, 0.0])
        assert under > 0 and len(beside) > 0
        assert np.all(x[beside, 1] > 0.75)
