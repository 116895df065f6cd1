"""The native-client endpoint: a WebSocket server attached to a :class:`SimulationLoop`.

:class:`NativeEndpoint` runs an asyncio event loop on its own thread with a ``websockets``
server on its own port. Each connection speaks :mod:`softbody_server.protocol`:

1. It has :data:`~protocol.HELLO_TIMEOUT` seconds to send a valid ``Hello`` with this
   server's protocol version and token; otherwise the connection is closed with a code and a
   one-line reason (``CLOSE_*`` in :mod:`~softbody_server.protocol`).
2. It receives ``Welcome``, then ``Topology``, then ``Frame`` messages at
   ``min(requested rate, loop stream rate)``; a new ``Topology`` precedes the first frame of
   every topology version (cut, neighbourhood change, reload).
3. Its commands are validated (index ranges, finite values) and handed to the loop's command
   queue; a rejected command (``UserError`` from the simulator) is answered by a ``Notice`` and
   the connection stays open. A malformed or oversized message closes only that connection.

The endpoint never touches the simulator directly: frames come from a loop subscription whose
callback (on the simulation thread) only hands the frame to the event loop; a topology's rest
positions travel in the loop's topology snapshot, the live parameters in the loop's snapshot.

A token is mandatory when ``host`` is not a loopback address.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from softbody_server import protocol as p
from softbody_server.errors import UserError
from softbody_server.runtime import commands
from softbody_server.runtime.wire import frame_message, topology_message  # noqa: F401 - re-export
from softbody_server.server.addresses import is_loopback

log = logging.getLogger("softbody.native")

MAX_CLIENTS = 16


def check_bind(host: str, token: str | None) -> None:
    """Refuse to serve a non-loopback address without a token (``UserError``)."""
    if not is_loopback(host) and not token:
        raise UserError(
            f"--token is required when the native endpoint binds to {host!r} (not loopback)"
        )


@dataclass
class EndpointStats:
    """Counters since the endpoint started (read from any thread)."""

    connections: int = 0
    clients: int = 0
    rejected: int = 0
    frames_sent: int = 0
    bytes_sent: int = 0
    commands: int = 0
    last_rejection: str = ""


class _Closing(Exception):
    """Close this connection with ``code`` and ``reason``."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code, self.reason = code, reason[:120]  # a close reason must fit 123 bytes


class NativeEndpoint:
    """Serve native clients for ``loop`` on ``ws://host:port``.

    Args:
        loop: the :class:`~softbody_server.runtime.loop.SimulationLoop` (started or not).
        host: bind address; anything but loopback needs ``token``.
        port: TCP port (0: any free one, see :attr:`port` after :meth:`start`).
        token: shared secret every ``Hello`` must carry (``None``: none needed, loopback only).
        builder: ``builder(source, resolution=...) -> Simulator`` for ``Reload`` (runs on the
            simulation thread); default: ``softbody_server.runtime.builder.default_builder``.
        source: what the current body was built from (``Reload`` with ``source=None``).
        textures: texture name -> volume side, announced in ``Welcome``.
        max_clients: connections beyond this are closed with a reason.
        hello_timeout: seconds a new connection has to send its ``Hello``.
    """

    def __init__(
        self,
        loop,
        *,
        host: str = "127.0.0.1",
        port: int = p.DEFAULT_PORT,
        token: str | None = None,
        builder: Callable[..., object] | None = None,
        source: str = "",
        textures: dict | None = None,
        max_clients: int = MAX_CLIENTS,
        hello_timeout: float = p.HELLO_TIMEOUT,
    ) -> None:
        check_bind(host, token)
        self.loop = loop
        self.host = host
        self.requested_port = int(port)
        self.token = token or ""
        self.builder = builder
        self.source = str(source)
        self.textures = dict(textures) if textures is not None else _texture_sides()
        self.max_clients = int(max_clients)
        self.hello_timeout = float(hello_timeout)
        self.stats = EndpointStats()
        self.port: int | None = None
        self._aloop: asyncio.AbstractEventLoop | None = None
        self._server = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._frame_cache: tuple | None = None  # (frame index, outputs, bytes)

    # --------------------------------------------------------------------------- lifecycle
    def start(self, timeout: float = 10.0) -> NativeEndpoint:
        """Bind and serve on a background thread; returns once listening (or raises)."""
        self._thread = threading.Thread(target=self._run, name="softbody-native", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise UserError("native endpoint did not start")
        if self._start_error is not None:
            raise UserError(
                f"native endpoint cannot listen on {self.host}:{self.requested_port}: "
                f"{self._start_error}"
            )
        log.info("native clients: ws://%s:%d", self.host, self.port)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        if self._aloop is not None and self._server is not None:
            asyncio.run_coroutine_threadsafe(self._shutdown(), self._aloop)
        if self._thread is not None:
            self._thread.join(timeout)

    def __enter__(self) -> NativeEndpoint:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        self._aloop = asyncio.new_event_loop()
        try:
            self._aloop.run_until_complete(self._serve())
        finally:
            self._aloop.close()

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        try:
            self._server = await serve(
                self._handle,
                self.host,
                self.requested_port,
                max_size=p.MAX_CLIENT_MESSAGE,
                compression=None,
                ping_interval=20,
                ping_timeout=20,
                close_timeout=2,
            )
        except OSError as exc:
            self._start_error = exc
            self._ready.set()
            return
        self.port = int(next(iter(self._server.sockets)).getsockname()[1])
        self._ready.set()
        await self._server.wait_closed()

    async def _shutdown(self) -> None:
        self._server.close(close_connections=True)
        await self._server.wait_closed()

    # ---------------------------------------------------------------------------- sessions
    def _reject(self, reason: str) -> None:
        self.stats.rejected += 1
        self.stats.last_rejection = reason
        log.info("native client rejected: %s", reason)

    async def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        self.stats.connections += 1
        session = None
        try:
            if self.stats.clients >= self.max_clients:
                raise _Closing(p.CLOSE_SERVER_ERROR, f"too many clients (max {self.max_clients})")
            hello = await self._hello(ws)
            self.stats.clients += 1
            session = _Session(self, ws, hello)
            await session.run()
        except _Closing as exc:
            self._reject(exc.reason)
            try:
                await ws.close(exc.code, exc.reason)
            except ConnectionClosed:
                pass
        except ConnectionClosed as exc:
            if exc.rcvd is not None and exc.rcvd.code == p.CLOSE_TOO_BIG:
                self._reject("message too big")
            elif exc.sent is not None and exc.sent.code == p.CLOSE_TOO_BIG:
                self._reject(f"message too big (limit {p.MAX_CLIENT_MESSAGE} bytes)")
        except Exception:  # a bug in one session must not take the endpoint down
            log.exception("native session failed")
            try:
                await ws.close(p.CLOSE_SERVER_ERROR, "internal server error")
            except ConnectionClosed:
                pass
        finally:
            if session is not None:
                session.close()
                self.stats.clients -= 1

    async def _hello(self, ws) -> p.Hello:
        try:
            data = await asyncio.wait_for(ws.recv(), self.hello_timeout)
        except TimeoutError:
            reason = f"no hello within {self.hello_timeout:g} s"
            raise _Closing(p.CLOSE_HELLO_TIMEOUT, reason) from None
        try:
            hello = p.decode(data, sender="client")
        except p.ProtocolError as exc:
            raise _Closing(p.CLOSE_MALFORMED, f"malformed message: {exc}") from None
        if not isinstance(hello, p.Hello):
            raise _Closing(p.CLOSE_MALFORMED, f"first message must be 'hello', not {hello.type!r}")
        if hello.protocol != p.PROTOCOL_VERSION:
            raise _Closing(
                p.CLOSE_WRONG_VERSION,
                f"protocol version {hello.protocol} not supported (server speaks "
                f"{p.PROTOCOL_VERSION})",
            )
        if not hmac.compare_digest(hello.token.encode(), self.token.encode()):
            reason = "wrong or missing token" if self.token else "this server expects no token"
            raise _Closing(p.CLOSE_UNAUTHENTICATED, reason)
        _check_rate(hello.rate)
        return hello

    # ------------------------------------------------------------------------ shared helpers
    def encoded_frame(self, frame, outputs: tuple) -> bytes:
        """Encode ``frame`` for ``outputs``; shared between sessions that want the same."""
        cache = self._frame_cache
        if cache is not None and cache[0] == frame.index and cache[1] == outputs:
            return cache[2]
        data = p.encode(frame_message(frame, outputs))
        self._frame_cache = (frame.index, outputs, data)
        return data

    def allowed_sources(self) -> set[str]:
        """What a client's ``Reload`` may name: bundled meshes and scenes, the current body."""
        from softbody_server.assets import bundled_meshes, bundled_scenes

        return set(bundled_meshes()) | set(bundled_scenes()) | {self.source}

    def build(self, source: str | None, resolution: int | None):
        builder = self.builder
        if builder is None:
            from softbody_server.runtime.builder import default_builder as builder
        options = {} if resolution is None else {"resolution": int(resolution)}
        return builder(source or self.source, **options)


def _check_rate(rate: float) -> None:
    if not 0 < rate <= p.MAX_RATE:
        raise _Closing(p.CLOSE_MALFORMED, f"rate must be in (0, {p.MAX_RATE:g}] Hz, got {rate:g}")


class _Session:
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
        self.particle_count = 0
        self.subscription = endpoint.loop.subscribe(self._loop_outputs(), callback=self._on_frame)

    def _loop_outputs(self) -> set[str]:
        return set(self.outputs) | {"positions"}  # positions: sizes and the topology check

    def _on_frame(self, frame) -> None:
        """Simulation thread: hand the frame to the event loop, nothing else."""
        self.aloop.call_soon_threadsafe(self._set_frame, frame)

    def _set_frame(self, frame) -> None:
        self.frame = frame
        self.new_frame.set()

    async def run(self) -> None:
        loop = self.endpoint.loop
        params = dict(loop.params)  # the loop's snapshot: a Welcome never waits for a reload
        await self.send(
            p.Welcome(
                protocol=p.PROTOCOL_VERSION,
                server=_version(),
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
                task.result()  # re-raise what ended the session (_Closing, closed, a bug)
        finally:
            for task in tasks:
                task.cancel()

    async def _receive(self) -> None:
        async for data in self.ws:
            await self._command(data)

    async def send(self, message: p.Message) -> None:
        await self.ws.send(p.encode(message))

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
            data = self.endpoint.encoded_frame(frame, self.outputs)
            await self.ws.send(data)
            self.sent_index = frame.index
            self.endpoint.stats.frames_sent += 1
            self.endpoint.stats.bytes_sent += len(data)
            last = time.perf_counter()

    async def _command(self, data) -> None:
        try:
            msg = p.decode(data, sender="client")
        except p.ProtocolError as exc:
            raise _Closing(p.CLOSE_MALFORMED, f"malformed message: {exc}") from None
        loop = self.endpoint.loop
        self.endpoint.stats.commands += 1
        if isinstance(msg, p.Hello):
            raise _Closing(p.CLOSE_MALFORMED, "hello sent twice")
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
            _check_rate(msg.rate)
            self.rate, self.outputs = msg.rate, tuple(msg.outputs)
            self.subscription.outputs = self._loop_outputs()
            self.sent_index = -1  # resend the current state with the new outputs
            if self.frame is not None:
                self.new_frame.set()
        elif isinstance(msg, (p.LocalForce, p.Cut)) and not self._indices_ok(msg.indices):
            return
        elif isinstance(msg, p.Cut) and len(msg.indices) == 0:
            return
        elif isinstance(msg, (p.LocalForce, p.ClearLocalForce, p.GlobalForce, p.Cut, p.SetParams)):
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
            self.aloop.call_soon_threadsafe(
                lambda: asyncio.ensure_future(self.notice("error", text))
            )

        future.add_done_callback(done)

    async def notice(self, level: str, message: str) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            await self.send(p.Notice(level=level, message=message))
        except ConnectionClosed:
            pass

    def close(self) -> None:
        self.subscription.close()


def _texture_sides() -> dict[str, int]:
    """Bundled volume texture name -> side (texels), as the client can load the same ones."""
    from softbody_server.assets import bundled_textures

    out = {}
    for name, path in bundled_textures().items():
        try:
            out[name] = int(np.load(path, mmap_mode="r").shape[0])
        except (OSError, ValueError, IndexError):
            continue
    return out


def _version() -> str:
    from softbody_server import __version__

    return __version__
