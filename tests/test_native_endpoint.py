"""The native endpoint against a real Simulator + SimulationLoop, over real WebSockets (no GL).

Rejections (token, version, garbage, oversized, no hello) close only the offending connection,
with a code and a reason; the loop keeps stepping and a connected client keeps being served.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from live import native_server
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from softbody_server import protocol as p
from softbody_server.errors import UserError
from softbody_server.runtime import commands

TOKEN = "s3cret-token"


@pytest.fixture(scope="module")
def server():
    with native_server(5, TOKEN, hello_timeout=0.5) as (loop, endpoint):
        yield loop, endpoint


def _remote(endpoint, **kw):
    from softbody_server.client.sources import RemoteSource

    kw.setdefault("token", TOKEN)
    src = RemoteSource(f"127.0.0.1:{endpoint.port}", **kw)
    assert src.wait_for(lambda s: s.topology is not None and s.frame is not None, 20)
    return src


def _sim_positions(loop) -> np.ndarray:
    return loop.submit(lambda sim: np.array(sim.positions)).result(5)


def test_token_is_required_off_loopback(server):
    from softbody_server.server.native import NativeEndpoint, is_loopback

    loop, _ = server
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5")
    with pytest.raises(UserError, match="--token is required"):
        NativeEndpoint(loop, host="0.0.0.0", port=0)
    NativeEndpoint(loop, host="0.0.0.0", port=0, token="x")  # accepted (not started)


def test_session_receives_welcome_topology_and_frames(server):
    loop, endpoint = server
    src = _remote(endpoint, outputs=("positions", "particle_stress", "spring_stress", "mesh"))
    try:
        assert src.welcome.protocol == p.PROTOCOL_VERSION
        assert src.welcome.params["gravity"] == [0.0, 0.0, 0.0]
        assert {"checker", "marble", "wood"} <= set(src.welcome.textures)
        topo, frame = src.topology, src.frame
        n = loop.submit(lambda sim: sim.model.particle_count).result(5)
        assert topo.rest_positions.shape == (n, 3) and topo.alive.shape == (n,)
        assert topo.springs.shape[1] == 2 and topo.cells.shape[1] == 8 and len(topo.faces)
        assert frame.positions.dtype == np.float32 and frame.positions.shape == (n, 3)
        assert frame.spring_stress.shape == (len(topo.springs),)
        assert frame.mesh_vertices.shape == topo.mesh_rest.shape
        # protocol 2: the frame on the wire has particle data only; the mesh came with the
        # topology's attachment and was embedded by the client
        assert not hasattr(frame.frame, "mesh_vertices")
        assert topo.mesh_corners.shape == (len(topo.mesh_rest), 8)
        np.testing.assert_allclose(frame.positions, _sim_positions(loop), atol=1e-4)
        # at rest without gravity: the frame shows the rest shape (offset by the scene)
        shift = frame.positions - topo.rest_positions
        np.testing.assert_allclose(shift, shift.mean(axis=0) + 0 * shift, atol=1e-4)
    finally:
        src.close()


def _rejected(endpoint, payloads, *, hello_first=False):
    """Send ``payloads`` on a raw connection; return (close code, reason)."""
    with connect(f"ws://127.0.0.1:{endpoint.port}", max_size=None, compression=None) as ws:
        if hello_first:
            ws.send(p.encode(p.Hello(protocol=p.PROTOCOL_VERSION, token=TOKEN)))
        for data in payloads:
            try:
                ws.send(data)
            except ConnectionClosed:
                break
        with pytest.raises(ConnectionClosed) as info:
            while True:
                ws.recv(timeout=5)
    rcvd = info.value.rcvd
    assert rcvd is not None, "the server must close with a code and reason"
    return rcvd.code, rcvd.reason


@pytest.mark.parametrize(
    ("name", "payloads", "hello_first", "code", "reason"),
    [
        (
            "wrong token",
            [p.encode(p.Hello(protocol=p.PROTOCOL_VERSION, token="guess"))],
            False,
            p.CLOSE_UNAUTHENTICATED,
            "token",
        ),
        (
            "no token",
            [p.encode(p.Hello(protocol=p.PROTOCOL_VERSION))],
            False,
            p.CLOSE_UNAUTHENTICATED,
            "token",
        ),
        (
            "wrong version",
            [p.encode(p.Hello(protocol=p.PROTOCOL_VERSION + 1, token=TOKEN))],
            False,
            p.CLOSE_WRONG_VERSION,
            "protocol version",
        ),
        (
            "version 1 client",
            [p.encode(p.Hello(protocol=1, token=TOKEN))],
            False,
            p.CLOSE_WRONG_VERSION,
            "protocol version 1 is too old: this server speaks 2 (frames carry positions only); "
            "upgrade the client",
        ),
        ("garbage", [b"\x00\x01garbage\xff" * 10], False, p.CLOSE_MALFORMED, "malformed"),
        ("text", ['{"type": "hello"}'], False, p.CLOSE_MALFORMED, "binary"),
        (
            "not hello first",
            [p.encode(p.Cut(indices=np.arange(3)))],
            False,
            p.CLOSE_MALFORMED,
            "first message must be 'hello'",
        ),
        ("garbage after hello", [b"\x02\x00\x00\x00{]"], True, p.CLOSE_MALFORMED, "JSON"),
        (
            "oversized",
            [b"\x00" * (p.MAX_CLIENT_MESSAGE + 1)],
            True,
            p.CLOSE_TOO_BIG,
            "",
        ),
        ("silent", [], False, p.CLOSE_HELLO_TIMEOUT, "no hello"),
    ],
)
def test_bad_connections_are_closed_with_a_reason_and_nothing_else_stops(
    server, name, payloads, hello_first, code, reason
):
    loop, endpoint = server
    good = _remote(endpoint)
    try:
        steps_before = loop._steps
        got_code, got_reason = _rejected(endpoint, payloads, hello_first=hello_first)
        assert got_code == code, (name, got_code, got_reason)
        assert reason in got_reason
        # the loop still steps, and the good client is still served (a pong and a command)
        time.sleep(0.2)
        assert loop._steps > steps_before + 5
        assert not good.closed
        good.ping(id=42)
        assert good.wait_for(lambda s: any(m.id == 42 for m, _ in s.pongs), 5)
        seq = good.frame.seq
        good.global_force((0.0, 0.0, 0.01))
        assert good.wait_for(lambda s: s.frame.seq > seq, 5)
        good.global_force((0.0, 0.0, 0.0))
    finally:
        good.close()


def test_commands_move_and_cut_the_servers_particles(server):
    loop, endpoint = server
    src = _remote(endpoint)
    try:
        n = len(src.topology.alive)
        before = _sim_positions(loop)
        picked = np.arange(0, n, 7, dtype=np.int32)[:6]
        direction = np.array([0.0, 0.0, -1.0])
        src.local_force(picked, direction, 2.0)
        time.sleep(0.3)
        src.clear_local_force()
        moved = _sim_positions(loop) - before
        moved -= moved.mean(axis=0)  # relative to the body (it may drift from earlier tests)
        along = moved[picked] @ direction
        assert np.all(along > 1e-4), along
        # mostly along the force: the sideways part is small
        assert np.all(np.linalg.norm(moved[picked], axis=1) < 2.0 * along)

        version = src.topology.version
        src.cut(picked)
        assert src.wait_for(lambda s: s.topology.version != version, 5)
        alive = src.topology.alive.astype(bool)
        assert not alive[picked].any() and alive.sum() == n - len(picked)
        assert not np.isin(src.topology.springs, picked).any()
        assert not np.isin(src.topology.cells, picked).any()
        assert not loop.submit(lambda sim: np.array(sim.alive)[picked].any()).result(5)

        # a rejected command is a notice; the connection stays open
        src.cut(np.array([n + 5]))
        src.set_params(stiffness=-1.0)
        assert src.wait_for(lambda s: len(s.notices) >= 2, 5)
        assert "out of range" in src.notices[0]
        assert "stiffness" in src.notices[1]
        assert not src.closed
    finally:
        src.close()


def test_frames_come_at_the_rate_the_client_asks_for(server):
    loop, endpoint = server
    slow = _remote(endpoint, rate=5.0)
    fast = _remote(endpoint, rate=100.0)
    try:
        loop.send(commands.SetGlobalForce(np.array([0.0, 0.0, 0.001])))  # keep the body moving
        start = fast.frames_received
        assert fast.wait_for(lambda s: s.frames_received > start + 10, 60)  # (after any JIT)
        counts = (slow.frames_received, fast.frames_received)
        time.sleep(1.0)
        slow_n = slow.frames_received - counts[0]
        fast_n = fast.frames_received - counts[1]
        assert 3 <= slow_n <= 6, (slow_n, fast_n, loop.stats.summary())  # 5 Hz
        assert fast_n > 3 * slow_n, (fast_n, slow_n)  # capped by the loop's stream rate
    finally:
        loop.send(commands.SetGlobalForce(np.zeros(3))).result(5)
        slow.close()
        fast.close()


def test_subscribe_changes_outputs_and_reload_sends_a_new_topology(server):
    loop, endpoint = server
    src = _remote(endpoint, outputs=("positions",))
    try:
        assert src.frame.mesh_vertices is None and src.frame.particle_stress is None
        src.subscribe(outputs=("positions", "mesh"), rate=30.0)
        assert src.wait_for(lambda s: s.frame.mesh_vertices is not None, 5)
        src.reload(source="/etc/passwd")
        assert src.wait_for(lambda s: any("not a bundled" in m for m in s.notices), 5)
        n = len(src.topology.alive)
        src.reload(resolution=3)
        assert src.wait_for(lambda s: len(s.topology.alive) != n, 30)
        # a new topology clears the frame until the first frame of that topology arrives
        assert src.wait_for(
            lambda s: s.frame is not None and s.frame.topology_version == s.topology.version, 5
        )
        assert len(src.frame.positions) == len(src.topology.alive)
    finally:
        src.close()
