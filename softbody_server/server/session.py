"""One native client's session on the :class:`~softbody_server.server.native.NativeEndpoint`:
its frame sender task and command receiver (the endpoint accepts, authenticates and hands the
connection over; see :mod:`softbody_server.server.native` for the session's rules)."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import TYPE_CHECKING

import numpy as np

from softbody_server import protocol as p
from softbody_server.errors import UserError
from softbody_server.runtime import commands
from softbody_server.runtime.wire import params_message, topology_message

if TYPE_CHECKING:
    from softbody_server.server.native import NativeEndpoint

log = logging.getLogger("softbody.native")


class Closing(Exception):
    """Close this connection with ``code`` and ``reason``."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code, self.reason = code, reason[:120]  # a close reason must fit 123 bytes


def check_rate(rate: float) -> None:
    if not 0 < rate <= p.MAX_RATE:
        raise Closing(p.CLOSE_MALFORMED, f"rate must be in (0, {p.MAX_RATE:g}] Hz, got {rate:g}")


class Session:
    """One authenticated connection: a frame sender task and the command receiver."""

    def __init__(self, endpoint: NativeEndpoint, ws, hello: p.Hello) -> None:
        self.endpoint = endpoint
        self.ws = ws
        self.rate = float(hello.rate)
        self.outputs = tuple(hello.outputs)
        self.aloop = asyncio.get_running_loop()
        self.new_frame = asyncio.Event()
        self.frame = None
        self.sent_version: int | None = None
        self.sent_index = -1
        self.sent_params: tuple | None = None  # (topology version, params) last sent
        self.particle_count = 0
        self.subscription = endpoint.loop.subscribe(self._loop_outputs(), callback=self._on_frame)

    def _loop_outputs(self) -> set[str]:
        # positions: sizes, the topology check, and the client embeds the mesh from them
        return (set(self.outputs) - {"mesh"}) | {"positions"}

    def _on_frame(self, frame) -> None:
        """Simulation thread: hand the frame to the event loop, nothing else."""
        call_soon(self.aloop, self._set_frame, frame)

    def _set_frame(self, frame) -> None:
        self.frame = frame
        self.new_frame.set()

    async def run(self) -> None:
        loop = self.endpoint.loop
        params = dict(loop.params)  # the loop's snapshot: a Welcome never waits for a reload
        await self.send(
            p.Welcome(
                protocol=p.PROTOCOL_VERSION,
                server=server_version(),
                rate=float(loop.rate),
                params=params,
                textures=self.endpoint.textures,
                source=self.endpoint.source,
            )
        )
        tasks = {asyncio.create_task(self._receive()), asyncio.create_task(self._send_frames())}
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                task.result()  # re-raise what ended the session (Closing, closed, a bug)
        finally:
            for task in tasks:
                task.cancel()
            # collect them all: the other one may have ended too (the connection closed under
            # both), and an exception never retrieved is logged with a traceback
            await asyncio.gather(*tasks, return_exceptions=True)

    async def _receive(self) -> None:
        async for data in self.ws:
            await self._command(data)

    async def send(self, message: p.Message | bytes) -> None:
        """Send one message; :class:`Closing` (``CLOSE_TOO_SLOW``) when the client does not take
        it in time."""
        data = message if isinstance(message, bytes) else p.encode(message)
        endpoint = self.endpoint
        limit = endpoint.slow_seconds + len(data) / endpoint.min_throughput
        try:
            await asyncio.wait_for(self.ws.send(data), limit)
        except TimeoutError:
            raise Closing(
                p.CLOSE_TOO_SLOW,
                f"client not reading: a {len(data)}-byte message still queued after {limit:.1f} s",
            ) from None

    async def _send_frames(self) -> None:
        last = 0.0
        while True:
            await self.new_frame.wait()
            wait = last + 1.0 / self.rate - time.perf_counter()
            if wait > 0:
                await asyncio.sleep(wait)
            self.new_frame.clear()
            frame = self.frame
            if frame is None or frame.index <= self.sent_index or frame.positions is None:
                continue
            version = int(frame.topology.version)
            if version != self.sent_version:
                await self.send(topology_message(frame.topology))
                self.sent_version = version
                self.particle_count = len(frame.topology.alive)
            await self._send_params(frame)
            data = self.endpoint.encoded_frame(frame, self.outputs)
            await self.send(data)
            self.sent_index = frame.index
            self.endpoint.stats.frames_sent += 1
            self.endpoint.stats.bytes_sent += len(data)
            last = time.perf_counter()

    async def _send_params(self, frame) -> None:
        """A :class:`~protocol.Params` before the first frame and whenever the live parameters
        (or the body, which sets the push strength) changed: any command publishes a frame
        with the loop's new snapshot, also at rest or paused."""
        key = (int(frame.topology.version), dict(frame.params))
        if key != self.sent_params:
            await self.send(params_message(frame.topology, frame.params))
            self.sent_params = key

    async def _command(self, data) -> None:
        try:
            msg = p.decode(data, sender="client")
        except p.ProtocolError as exc:
            raise Closing(p.CLOSE_MALFORMED, f"malformed message: {exc}") from None
        loop = self.endpoint.loop
        self.endpoint.stats.commands += 1
        if isinstance(msg, p.Hello):
            raise Closing(p.CLOSE_MALFORMED, "hello sent twice")
        if isinstance(msg, p.Ping):
            frame = self.frame
            await self.send(
                p.Pong(
                    id=msg.id,
                    client_time=msg.client_time,
                    server_time=time.perf_counter(),
                    seq=frame.index if frame is not None else 0,
                )
            )
        elif isinstance(msg, p.Subscribe):
            check_rate(msg.rate)
            self.rate, self.outputs = msg.rate, tuple(msg.outputs)
            self.subscription.outputs = self._loop_outputs()
            self.sent_index = -1  # resend the current state with the new outputs
            if self.frame is not None:
                self.new_frame.set()
        elif isinstance(msg, (p.LocalForce, p.Grab, p.Cut)) and not self._indices_ok(msg.indices):
            return
        elif isinstance(msg, p.Cut) and len(msg.indices) == 0:
            return
        elif isinstance(msg, (p.LocalForce, p.Grab, p.ClearLocalForce, p.GlobalForce, p.Cut,
                              p.SetParams)):  # fmt: skip
            try:
                command = commands.from_message(msg)
            except UserError as exc:
                await self.notice("error", str(exc))
                return
            self._report(loop.send(command), msg.type)
        elif isinstance(msg, p.Reload):
            if msg.resolution is not None and not 1 <= msg.resolution <= 512:
                await self.notice("error", f"reload: resolution {msg.resolution} not in 1..512")
                return
            endpoint = self.endpoint
            if msg.source and msg.source not in endpoint.allowed_sources():
                # a client must not make the server open arbitrary files
                await self.notice(
                    "error", f"reload: {msg.source[:60]!r} is not a bundled mesh or scene"
                )
                return

            def build(source=msg.source, resolution=msg.resolution):
                return endpoint.build(source, resolution)

            future = loop.send(commands.Reload(build))
            if msg.source:
                future.add_done_callback(
                    lambda f, s=msg.source: f.exception() is None and setattr(endpoint, "source", s)
                )
            self._report(future, "reload")

    def _indices_ok(self, indices: np.ndarray) -> bool:
        """Index range check against the topology this client was sent; a stale index (a
        reload in flight) is a notice, not a protocol violation."""
        n = self.particle_count
        if len(indices) and (indices.min() < 0 or indices.max() >= n):
            asyncio.ensure_future(
                self.notice("error", f"particle index out of range (0..{n - 1}); ignored")
            )
            return False
        return True

    def _report(self, future, what: str) -> None:
        """Send a Notice when the command fails (UserError: the user's message)."""

        def done(f) -> None:
            exc = f.exception()
            if exc is None:
                return
            text = str(exc) if isinstance(exc, UserError) else f"{what} failed: {exc}"
            call_soon(self.aloop, lambda: asyncio.ensure_future(self.notice("error", text)))

        future.add_done_callback(done)

    async def notice(self, level: str, message: str) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            await self.send(p.Notice(level=level, message=message))
        except ConnectionClosed:
            pass
        except Closing as exc:  # not reading: drop it (the frame sender may not be sending)
            self.endpoint._reject(exc.reason)
            self.endpoint.stats.slow_drops += 1
            await self.endpoint._close(self.ws, exc.code, exc.reason)

    def close(self) -> None:
        self.subscription.close()


def call_soon(aloop: asyncio.AbstractEventLoop, fn, *args) -> None:
    """``aloop.call_soon_threadsafe(fn, *args)`` from another thread; nothing once the endpoint's
    event loop has closed (a frame or a command result arriving during shutdown)."""
    try:
        aloop.call_soon_threadsafe(fn, *args)
    except RuntimeError:  # "Event loop is closed"
        pass


def server_version() -> str:
    from softbody_server import __version__

    return __version__
