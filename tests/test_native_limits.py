"""The native endpoint's limits against hostile clients (issue 13, items 4 and 7), over real
WebSockets (``websockets``' own asyncio client) to a real endpoint, loop and simulator.

- A client that sends ``hello`` and never reads is dropped once its messages stay queued for
  ``slow_seconds`` (plus their size at ``min_throughput``), so 16 of them cannot hold the 16
  slots: a new client is served within a bounded time.
- One address holds at most ``max_per_address`` connections; other addresses are unaffected.
- Headers that used to escape the decoder (deep nesting, huge integers) close with 4400 and a
  reason, with no traceback logged, and the loop keeps stepping.
"""

from __future__ import annotations

import asyncio
import logging
import struct
import sys
import threading
import time
import traceback

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from softbody_server import protocol as p
from softbody_server.runtime.builder import warm_up as warm_up_forces

ALL_OUTPUTS = ("positions", "particle_stress", "spring_stress", "mesh")


@pytest.fixture(scope="module")
def streaming_loop():
    """A loop that never comes to rest (``rest_speed=0``): frames go out at 50 Hz for as long as
    anyone subscribes, as for a body that keeps moving."""
    from softbody_server.physics.simulator import Simulator
    from softbody_server.runtime.loop import SimulationLoop

    sim = Simulator.from_mesh("cube", resolution=8)
    sim.set_params(gravity=(0.0, 0.0, 0.0))
    warm_up_forces(sim)
    loop = SimulationLoop(sim, rest_speed=0.0, log_every=0).start()
    yield loop
    loop.stop()


def _endpoint(loop, **options):
    from softbody_server.server.native import NativeEndpoint

    return NativeEndpoint(loop, port=0, source="cube", **options).start()


def _hello(**kw) -> bytes:
    kw.setdefault("outputs", ALL_OUTPUTS)
    kw.setdefault("rate", 240.0)
    return p.encode(p.Hello(protocol=p.PROTOCOL_VERSION, **kw))


async def _until(predicate, timeout: float, what: str) -> float:
    """Seconds until ``predicate()`` holds (polled); fails after ``timeout``."""
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.05)
    return time.monotonic() - t0


async def _served(url: str, **connect_options) -> p.Frame:
    """Connect, say hello and read until the first frame: Welcome, Topology, Frame."""
    async with connect(url, max_size=None, compression=None, **connect_options) as ws:
        await ws.send(_hello(outputs=("positions",)))
        kinds = []
        async with asyncio.timeout(20):
            while True:
                msg = p.decode(await ws.recv(), sender="server")
                kinds.append(msg.type)
                if isinstance(msg, p.Frame):
                    break
        assert kinds[:2] == ["welcome", "topology"], kinds
        return msg


async def _refused(url: str, data: bytes | None = None, **connect_options) -> tuple[int, str]:
    """The close code and reason the server answers ``data`` (or a bare connection) with."""
    async with connect(url, max_size=None, compression=None, **connect_options) as ws:
        with pytest.raises(ConnectionClosed) as info:
            async with asyncio.timeout(10):
                if data is not None:
                    await ws.send(data)  # the server may close first (a limit on connect)
                while True:
                    await ws.recv()
    rcvd = info.value.rcvd
    assert rcvd is not None, "closed without a close frame"
    return rcvd.code, rcvd.reason


@pytest.mark.slow
def test_clients_that_never_read_cannot_hold_every_slot(streaming_loop):
    endpoint = _endpoint(streaming_loop, max_clients=16, max_per_address=32, slow_seconds=2.0)
    url = f"ws://127.0.0.1:{endpoint.port}"

    async def scenario() -> float:
        hogs = []
        try:
            for _ in range(16):
                # max_queue=1: the client library stops reading the socket once one message
                # waits unread, as a client that never calls recv() does
                ws = await connect(url, max_size=None, compression=None, max_queue=1)
                await ws.send(_hello())
                hogs.append(ws)
            await _until(lambda: endpoint.stats.clients == 16, 20, "16 sessions")
            code, reason = await _refused(url, _hello())  # every slot is held: the 17th is not
            assert (code, reason) == (p.CLOSE_TOO_MANY, "too many clients (max 16)")

            # each hog's messages back up and stay queued: dropped, slots freed
            waited = await _until(lambda: endpoint.stats.clients == 0, 60, "the hogs to be dropped")
            assert endpoint.stats.slow_drops >= 16
            assert "not reading" in endpoint.stats.last_rejection
            frame = await _served(url)  # and a client that reads is served again
            assert frame.positions is not None and len(frame.positions) == 9**3
            return waited
        finally:
            for ws in hogs:
                ws.transport.abort()

    try:
        waited = asyncio.run(scenario())
    finally:
        endpoint.stop()
    # slow_seconds + one frame at min_throughput, after the socket buffers have filled
    assert waited < 30, f"hogs held their slots for {waited:.1f} s"


def test_connections_per_address_are_bounded(streaming_loop):
    endpoint = _endpoint(streaming_loop, max_per_address=3)
    url = f"ws://127.0.0.1:{endpoint.port}"

    async def drain(ws):
        try:
            async for _ in ws:
                pass
        except ConnectionClosed:
            pass

    async def scenario() -> None:
        held, readers = [], []
        try:
            for _ in range(3):  # three clients from 127.0.0.1 that read what they are sent
                ws = await connect(url, max_size=None, compression=None)
                await ws.send(_hello(outputs=("positions",)))
                held.append(ws)
                readers.append(asyncio.create_task(drain(ws)))
            await _until(lambda: endpoint.stats.clients == 3, 20, "three sessions")
            code, reason = await _refused(url)  # a fourth from there, even before its hello
            assert code == p.CLOSE_TOO_MANY
            assert reason == "too many connections from this address (max 3)"
            # another address is not affected (every 127.x.y.z is this machine's loopback)
            frame = await _served(url, local_addr=("127.0.0.2", 0))
            assert frame.positions is not None
            # one leaves: its address may connect again
            await held.pop().close()
            await _until(lambda: endpoint.stats.clients == 2, 10, "the session to end")
            await _served(url)
        finally:
            for ws in held:
                await ws.close()
            await asyncio.gather(*readers, return_exceptions=True)

    try:
        asyncio.run(scenario())
    finally:
        endpoint.stop()


def _stacks() -> str:
    """Every thread's stack, by name."""
    names = {t.ident: t.name for t in threading.enumerate()}
    return "\n".join(
        f"--- thread {names.get(ident, ident)}\n" + "".join(traceback.format_stack(frame))
        for ident, frame in sys._current_frames().items()
    )


def _raw(header: bytes) -> bytes:
    return struct.pack("<I", len(header)) + header + b"\0" * ((-len(header)) % 4)


@pytest.mark.parametrize(
    "first, data, reason",
    [
        (None, _raw(b"[" * 20_000 + b"]" * 20_000), "malformed message: header is nested too"),
        (
            None,
            _raw(b'{"type":"hello","protocol":1,"rate":' + str(10**400).encode() + b"}"),
            "malformed message: integer 1000",
        ),
        (
            _hello(outputs=("positions",)),
            _raw(b'{"type":"set_params","changes":{"stiffness":' + str(10**400).encode() + b"}}"),
            "malformed message: integer 1000",
        ),
    ],
    ids=["nested-20000", "hello-rate-10^400", "set-params-stiffness-10^400"],
)
def test_headers_that_escaped_the_decoder_close_with_4400(streaming_loop, caplog, first, data,
                                                          reason):  # fmt: skip
    endpoint = _endpoint(streaming_loop)
    url = f"ws://127.0.0.1:{endpoint.port}"

    sent_at = []

    async def scenario():
        async with connect(url, max_size=None, compression=None) as ws:
            try:
                async with asyncio.timeout(10):
                    if first is not None:
                        await ws.send(first)
                    await ws.send(data)
                    sent_at.append(time.time())
                    while True:
                        await ws.recv()
            except ConnectionClosed as exc:
                return exc.rcvd
            except TimeoutError:
                # seen once in CI: the rejection logged, no close within 10 s. Say where every
                # thread was (the endpoint's event loop among them) and when the server rejected.
                rejected = [r.created - sent_at[0] for r in caplog.records if sent_at]
                print(f"rejection logged {rejected} s after the send; {endpoint.stats}")
                print(_stacks())
                raise
        pytest.fail("the connection did not close")

    steps = streaming_loop.stats.steps
    with caplog.at_level(logging.INFO):
        try:
            rcvd = asyncio.run(scenario())
        finally:
            endpoint.stop()
    assert rcvd is not None and rcvd.code == p.CLOSE_MALFORMED
    assert rcvd.reason.startswith(reason), rcvd.reason
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not errors, [r.getMessage() for r in errors]  # no "native session failed" traceback
    time.sleep(1.0)  # the stats refresh twice a second
    assert streaming_loop.stats.steps > steps  # the loop steps on
