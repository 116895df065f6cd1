"""The viser viewer without a browser: picking, palette split, uploads, render modes, serve CLI.

These drive the real Simulator and a real viser server; the "client" is a raw websocket speaking
viser's protocol (what a browser sends first is its camera; that makes it a client).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from live import (
    CAMERA,
    RawClient,  # noqa: F401 - other tests and scripts import it from here
    positions,
    served_viewer,
    wait_for,
)

from softbody_server.assets import bundled_meshes
from softbody_server.errors import UserError
from softbody_server.runtime import commands
from softbody_server.server.viewer.palette import make_palette, split_by_palette
from softbody_server.server.viewer.picking import direction_from_angles, pick_particles
from softbody_server.viz import cube_instances, stress_colours


# ------------------------------------------------------------------------------ pure parts
def test_pick_selects_around_the_first_hit_along_the_ray():
    g = np.stack(np.meshgrid(*[np.arange(5) * 0.1] * 3, indexing="ij"), -1).reshape(-1, 3)
    alive = np.ones(len(g), bool)
    # A ray down -z through the column x = y = 0.2: the first hit is the particle at z = 0.4.
    idx, hit = pick_particles(
        g, alive, (0.2, 0.2, 2.0), (0, 0, -3.0), hit_radius=0.05, radius=0.101
    )
    np.testing.assert_allclose(hit, [0.2, 0.2, 0.4])
    expected = np.flatnonzero(np.linalg.norm(g - hit, axis=1) <= 0.101)
    assert sorted(idx) == sorted(expected) and len(idx) == 6  # itself + 5 face neighbours
    # Removed particles are neither hit nor selected: the hit moves one layer down.
    alive[np.flatnonzero(np.all(np.isclose(g, [0.2, 0.2, 0.4]), axis=1))] = False
    idx, hit = pick_particles(g, alive, (0.2, 0.2, 2.0), (0, 0, -1), hit_radius=0.05, radius=0.01)
    np.testing.assert_allclose(hit, [0.2, 0.2, 0.3])
    # A ray that passes beside the block, or points away from it, selects nothing.
    assert pick_particles(g, alive, (2, 2, 2), (0, 0, -1), hit_radius=0.05, radius=0.1)[1] is None
    assert (
        pick_particles(g, alive, (0.2, 0.2, 2), (0, 0, 1), hit_radius=0.05, radius=0.1)[1] is None
    )


def test_stress_colours_go_from_black_to_red():
    c = stress_colours(np.array([0.0, 0.5, 1.0, 7.0, np.nan], np.float32))
    assert c.dtype == np.uint8
    np.testing.assert_array_equal(c[:, 1:], 0)
    np.testing.assert_array_equal(c[:, 0], [0, 127, 255, 255, 0])


def test_force_direction_angles():
    np.testing.assert_allclose(direction_from_angles(0, 0), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(direction_from_angles(90, 0), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(direction_from_angles(0, -90), [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(direction_from_angles(37, 21)), 1.0)


def test_palette_split_keeps_every_face_once_and_colours_them_by_texture():
    from softbody_server.geometry.mesh import load_mesh
    from softbody_server.textures import load_texture, sample_trilinear

    mesh = load_mesh(bundled_meshes()["sphere"])
    colours = sample_trilinear(load_texture("marble"), mesh.vertices)
    palette = make_palette(colours, mesh.faces, 12)
    parts = split_by_palette(colours, mesh.faces, palette)
    rebuilt = np.concatenate([ids[f] for ids, f in zip(parts.vertex_ids, parts.faces, strict=True)])
    key = lambda f: np.sort(np.sort(f, axis=1).view("i8,i8,i8").ravel())  # noqa: E731
    np.testing.assert_array_equal(key(rebuilt.astype(np.int64)), key(mesh.faces.astype(np.int64)))
    # Each part's colour is close to the sampled colours of its vertices (palette quantisation).
    for colour, ids in zip(parts.palette, parts.vertex_ids, strict=True):
        err = np.abs(colours[ids].astype(float).mean(axis=0) - colour).max()
        assert err < 60
    assert len(mesh.vertices) <= parts.sent_vertices < 3 * len(mesh.vertices)


def test_cube_instances_of_a_unit_cell():
    corners = np.array([[x, y, z] for z in (0, 2) for y in (0, 1) for x in (0, 0.5)], float)
    centres, sizes = cube_instances(corners, np.arange(8).reshape(1, 8))
    np.testing.assert_allclose(centres, [[0.25, 0.5, 1.0]])
    np.testing.assert_allclose(sizes, [[0.5, 1.0, 2.0]])


# ------------------------------------------------------------------ app with a real server
def stalled_client(port: int):
    """A viser client that reports its camera and then never reads: its TCP window fills up."""
    import os
    import socket
    import struct

    import msgspec
    import viser

    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", port))
    sock.sendall(
        (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
            f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: viser-v{viser.__version__}"
            "\r\n\r\n"
        ).encode()
    )
    assert b" 101 " in sock.recv(1024)
    payload = msgspec.msgpack.encode(CAMERA)
    mask = os.urandom(4)
    masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    sock.sendall(struct.pack("!BBH", 0x82, 0x80 | 126, len(payload)) + mask + masked)
    return sock


@pytest.fixture(scope="module")
def served():
    with served_viewer() as (app, loop, client):
        yield app, loop, client


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("broken.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n", "broken.ply"),
        ("noise.stl", bytes(range(256)) * 8, "noise.stl"),
        ("empty.obj", b"# nothing here\n", "empty.obj"),
        ("mesh.docx", b"PK\x03\x04", "unsupported mesh type"),
    ],
)
def test_bad_upload_notifies_and_keeps_the_body(served, name, content, message):
    app, loop, _ = served
    before = (loop.simulator, loop.topology.version, len(app.events))
    app.upload_mesh(name, content)
    time.sleep(0.2)
    assert (loop.simulator, loop.topology.version) == before[:2]
    new = app.events[before[2] :]
    assert len(new) == 1 and "rejected" in new[0] and message in new[0], new


def test_too_large_upload_is_rejected_before_parsing(served, monkeypatch):
    from softbody_server.server.viewer import uploads

    app, loop, _ = served
    monkeypatch.setattr(uploads, "MAX_UPLOAD_BYTES", 1000)
    n = len(app.events)
    app.upload_mesh("big.obj", b"v 0 0 0\n" * 500)
    assert "upload limit" in app.events[n]


def test_bad_texture_upload_keeps_the_texture(served):
    app, _, _ = served
    volume = app._volume
    n = len(app.events)
    app.upload_texture("bad.npy", b"\x93NUMPY garbage")
    app.upload_texture("pic.png", b"\x89PNG")
    assert app._volume is volume
    assert len(app.events) == n + 2 and all("Texture rejected" in e for e in app.events[n:])


def test_render_modes_switch_nodes_and_requested_outputs(served):
    app, loop, client = served
    for mode, node, output in [
        ("particles", "/body/particles", "particle_stress"),
        ("springs", "/body/springs", "spring_stress"),
        ("cubes", "/body/cubes", "particle_stress"),
        ("mesh", "/body/mesh/0", "mesh"),
    ]:
        app.set_render_mode(mode)
        assert output in app.subscription.outputs
        wait_for(lambda node=node: node in app.node_names(), what=f"{node} node")
    assert "spring_stress" not in app.subscription.outputs  # mesh mode: no spring stress
    with pytest.raises(UserError):
        app.set_render_mode("wireframe")
    frames = client.frames
    loop.send(commands.SetGlobalForce(np.array([0.0, 1.0, 0.0])))  # keep it moving
    wait_for(lambda: client.frames > frames + 5, what="frames reaching the client")
    loop.send(commands.SetGlobalForce(np.zeros(3))).result(5)


def test_a_client_that_stops_reading_slows_neither_physics_nor_others(served):
    app, loop, client = served
    app.set_render_mode("mesh")
    sock = stalled_client(app.port)
    try:
        wait_for(lambda: len(app.server.get_clients()) == 2, what="the stalled client")
        steps0, missed0, frames0 = loop._steps, loop._missed, client.frames
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 3.0:  # keep the body moving: frames keep coming
            angle = 4.0 * (time.perf_counter() - t0)
            loop.send(commands.SetGlobalForce(0.05 * np.array([np.cos(angle), 0.5, np.sin(angle)])))
            time.sleep(0.1)
        span = time.perf_counter() - t0
        loop.send(commands.SetGlobalForce(np.zeros(3))).result(5)
        rate = (loop._steps - steps0) / span
        fps = (client.frames - frames0) / span
        missed = (loop._missed - missed0) / max(1, loop._steps - steps0)
        # Loose bounds (a shared 2-core test machine); the benchmark checks the real targets.
        assert rate > 90 and missed < 0.2 and fps > 15, (rate, missed, fps)
    finally:
        sock.close()


def test_push_moves_the_picked_particles_along_the_ray_and_cut_removes_them(served):
    app, loop, _ = served
    loop.send(commands.Reset()).result(5)
    strength = app.body_strength()  # a click is balanced: it dents (2.5 cm here), not moves
    app.gui_strength.value = strength
    app.gui_radius.value = 0.3
    wait_for(lambda: loop.simulator.params.force_strength == strength, what="force strength")
    wait_for(lambda: loop.at_rest, timeout=30, what="the body to settle")
    before = positions(loop)
    origin, direction = np.array([0.5, 0.5, 3.0]), np.array([0.0, 0.0, -1.0])
    idx = app.apply_ray(origin, direction, tool="push", hold=1.0)
    assert 1 < len(idx) < len(before) / 2
    # The pushed particles move along the ray (-z), against the body as a whole: a dent.
    wait_for(lambda: (positions(loop) - before)[idx, 2].mean() < -0.01, what="the push")
    after = positions(loop)
    moved = (after - before)[idx].mean(axis=0)
    dent = moved - (after - before).mean(axis=0)
    assert dent[2] < -1e-3 and abs(dent[2]) > 3 * max(abs(dent[0]), abs(dent[1]))
    app.release()
    wait_for(lambda: loop.at_rest, timeout=30, what="the body to settle again")
    alive_before = loop.topology.particle_count
    idx = app.apply_ray(origin, direction, tool="cut")
    wait_for(lambda: loop.topology.particle_count == alive_before - len(idx), what="the cut")
    assert not loop.topology.alive[idx].any()


def test_drag_grab_point_selects_particles_near_it(served):
    app, loop, _ = served
    wait_for(lambda: app._frame is not None and app._frame.positions is not None, what="frame")
    pos = app._frame.positions
    alive = app._frame.topology.alive
    target = pos[np.flatnonzero(alive)[0]] + 0.01
    idx = app.apply_at(target, (0.0, 0.0, -1.0), tool="pull", hold=0.05)
    assert len(idx) > 0 and app.last_pick[0] == "pull"
    assert np.all(np.linalg.norm(pos[idx] - app.last_pick[2], axis=1) <= app.gui_radius.value)
    # A grab point far from every particle selects nothing.
    assert len(app.apply_at((9.0, 9.0, 9.0), (0.0, 0.0, -1.0), tool="push")) == 0


def test_gui_controls_reach_the_simulation(served):
    app, loop, _ = served
    springs = loop.topology.spring_count
    app.gui_neighbours.value = "6"
    wait_for(lambda: loop.topology.spring_count < springs, what="6-neighbour springs")
    assert loop.simulator.params.neighbours == 6
    app.gui_integrator.value = "verlet"
    wait_for(lambda: loop.simulator.params.integrator == "verlet", what="integrator")
    app.gui_gravity.value = -5.0
    wait_for(lambda: loop.simulator.params.gravity[1] == -5.0, what="gravity")
    app.gui_pause.value = True
    wait_for(lambda: loop.simulator.paused, what="pause")
    t = loop.simulator.time
    time.sleep(0.2)
    assert loop.simulator.time == t
    loop.send(commands.StepOnce()).result(5)
    assert loop.simulator.time == pytest.approx(t + loop.simulator.params.dt)
    app.gui_pause.value = False
    wait_for(lambda: not loop.simulator.paused, what="resume")
    app.gui_neighbours.value = "26"
    app.gui_integrator.value = "semi-implicit-euler"
    app.gui_gravity.value = -9.8
    wait_for(lambda: loop.topology.spring_count == springs, what="26-neighbour springs")


def test_lazy_mesh_matches_the_simulators_own_embedding(served):
    from softbody_server.runtime.frames import LazyMesh, embedded_parts

    _, loop, _ = served
    loop.send(commands.SetGlobalForce(np.array([0.0, 0.5, 0.2])))
    time.sleep(0.2)

    def both(sim):
        assert embedded_parts(sim)  # the mesh is embedded off the simulation thread
        return LazyMesh.of(sim), sim.mesh_vertices()

    # generous: the command waits for a step boundary, and a loaded machine, or a kernel the
    # earlier tests' settings compile on first use, can hold the loop for seconds
    lazy, (vertices, normals) = loop.submit(both).result(60)
    loop.send(commands.SetGlobalForce(np.zeros(3))).result(60)
    v, n = lazy.get()  # embedded here, on the test's thread
    assert not v.flags.writeable and v.dtype == np.float32
    np.testing.assert_allclose(v, vertices, atol=1e-6)
    np.testing.assert_allclose(n, normals, atol=1e-5)
    assert lazy.get()[0] is v  # computed once


def test_external_force_panel_toggle_and_pulses(served):
    from softbody_server.server.viewer import forces as app_module

    app, loop, _ = served
    s = float(app.gui_global_strength.value)  # the global force's own strength, not the push's
    assert s == pytest.approx(float(loop.params["global_strength"]))
    assert s < 0.1 * float(app.gui_strength.value)
    app.gui_xz.value, app.gui_yz.value = 90.0, 0.0
    app.gui_global.value = True  # toggled on: strength along +z
    wait_for(lambda: np.allclose(app._total_global_force(), [0, 0, s], atol=1e-9), what="on")
    app._pulse("press")  # X: press down, for PULSE_SECONDS (key repeat extends it)
    np.testing.assert_allclose(app._total_global_force(), [0, -s, s], atol=1e-9)
    time.sleep(app_module.PULSE_SECONDS + 0.1)
    np.testing.assert_allclose(app._total_global_force(), [0, 0, s], atol=1e-9)
    app.gui_global.value = False
    wait_for(lambda: not np.any(app._total_global_force()), what="off")
    loop.send(commands.SetGlobalForce(np.zeros(3))).result(5)


def test_moving_the_global_strength_slider_changes_a_force_that_is_on(served):
    """The toggle (and a pulse) follow the strength slider at once, not at the next toggle."""
    app, loop, _ = served

    def applied():  # the force the simulation has, read on its thread
        return loop.submit(lambda sim: sim.control.global_force.copy()).result(60)

    s = float(app.gui_global_strength.value)
    app.gui_xz.value, app.gui_yz.value = 90.0, 0.0
    app.gui_global.value = True
    wait_for(lambda: np.allclose(applied(), [0, 0, s], atol=1e-9), what="on", timeout=60)
    app.gui_global_strength.value = 2 * s
    wait_for(lambda: np.allclose(applied(), [0, 0, 2 * s], atol=1e-9), what="stronger", timeout=60)
    app._pulse("lift")
    wait_for(lambda: np.allclose(applied(), [0, 2 * s, 2 * s], atol=1e-9), what="lift", timeout=60)
    app.gui_global.value = False
    app.gui_global_strength.value = s
    wait_for(lambda: not np.any(applied()), what="off", timeout=60)


def test_good_upload_replaces_the_body(served):
    app, loop, _ = served
    path = bundled_meshes()["sphere"]
    old = loop.simulator
    app.upload_mesh("ball.ply", path.read_bytes())
    wait_for(lambda: loop.simulator is not old, what="the new body")
    wait_for(lambda: loop.topology is not None and loop.topology.vertex_count == 2562, what="topo")
    assert app.source.endswith("ball.ply")


def test_serve_reachability_messages():
    from softbody_server.commands.serve import is_loopback, reachability

    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0")
    local = " ".join(reachability("127.0.0.1", 8080))
    assert "other machines cannot connect" in local and "ssh -L 8080:127.0.0.1:8080" in local
    public = " ".join(reachability("0.0.0.0", 8080))
    assert "REACHABLE FROM OTHER MACHINES" in public


def test_serve_cli_bad_mesh_exits_2(capsys):
    from softbody_server.cli import main

    assert main(["serve", "no-such-mesh.obj", "--port", "0", "--duration", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("softbody: error: no-such-mesh.obj") and "Traceback" not in err


def test_serve_command_prints_the_address_and_answers_http():
    import re
    import subprocess
    import sys
    import urllib.request

    proc = subprocess.Popen(
        [sys.executable, "-m", "softbody_server", "serve", "cube", "--resolution", "4",
         "--port", "0", "--native-port", "0", "--duration", "20", "--log-every", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    try:
        url = None
        for line in proc.stdout:
            match = re.search(r"open (http://127\.0\.0\.1:\d+)", line)
            if match:
                url = match.group(1)
                break
        assert url is not None, "serve printed no address"
        # What the Dockerfile's HEALTHCHECK does.
        with urllib.request.urlopen(url + "/", timeout=10) as reply:
            assert reply.status == 200 and b"<html" in reply.read(2000).lower()
        proc.terminate()  # SIGTERM (docker stop): a clean stop, exit status 0
        rest = proc.communicate(timeout=30)[0]
        assert proc.returncode == 0 and "softbody: stopped" in rest, rest[-500:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_one_loopback_rule_for_both_endpoints():
    import softbody_server.commands.serve as serve
    import softbody_server.server.native as native
    from softbody_server.server.addresses import is_loopback

    assert serve.is_loopback is is_loopback and native.is_loopback is is_loopback
    for host in ("localhost", "LOCALHOST", "localhost.localdomain", "127.0.0.1", "127.8.9.1",
                 "::1", "[::1]", "::ffff:127.0.0.1"):  # fmt: skip
        assert is_loopback(host), host
    for host in ("", "0.0.0.0", "::", "[::]", "192.168.1.4", "10.0.0.1", "example.org",
                 "localhost.example.org", "::ffff:10.0.0.1", "127.0.0.1.nip.io"):  # fmt: skip
        assert not is_loopback(host), host
