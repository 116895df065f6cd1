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
4. A client that does not read what it is sent is dropped (``CLOSE_TOO_SLOW``): frames are sent
   one at a time, newest first, and a message that stays queued (the socket's send buffer above
   its high-water mark) for more than ``slow_seconds`` plus its size at ``min_throughput`` ends
   the connection. At most ``max_clients`` sessions, and ``max_per_address`` connections from
   one address (pending ones included), are open at a time (``CLOSE_TOO_MANY``).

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
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from softbody_server import protocol as p
from softbody_server.errors import UserError
from softbody_server.runtime.wire import frame_message, topology_message  # noqa: F401 - re-export
from softbody_server.server.addresses import is_loopback
from softbody_server.server.session import Closing as _Closing
from softbody_server.server.session import Session as _Session
from softbody_server.server.session import call_soon as _call_soon
from softbody_server.server.session import check_rate as _check_rate

log = logging.getLogger("softbody.native")

MAX_CLIENTS = 16
#: Connections one address may hold open (with or without a ``Hello``).
MAX_PER_ADDRESS = 8
#: Seconds a message may stay queued (the client not reading) before the client is dropped ...
SLOW_SECONDS = 5.0
#: ... plus its size at this rate [bytes/s] (a big topology on a slow link is not a stuck client).
MIN_THROUGHPUT = 256 * 1024
#: Seconds a close handshake may take before the connection is cut.
CLOSE_TIMEOUT = 2.0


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
    slow_drops: int = 0
    last_rejection: str = ""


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
        max_clients: sessions beyond this are closed with a reason.
        max_per_address: open connections one client address may hold.
        hello_timeout: seconds a new connection has to send its ``Hello``.
        slow_seconds, min_throughput: a message not taken by the client within
            ``slow_seconds + size / min_throughput`` seconds drops that client.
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
        max_per_address: int = MAX_PER_ADDRESS,
        hello_timeout: float = p.HELLO_TIMEOUT,
        slow_seconds: float = SLOW_SECONDS,
        min_throughput: float = MIN_THROUGHPUT,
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
        self.max_per_address = int(max_per_address)
        self.hello_timeout = float(hello_timeout)
        self.slow_seconds = float(slow_seconds)
        self.min_throughput = float(min_throughput)
        self.stats = EndpointStats()
        self.port: int | None = None
        self._aloop: asyncio.AbstractEventLoop | None = None
        self._server = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stopping: asyncio.Event | None = None
        self._grace = 0.5
        self._start_error: BaseException | None = None
        self._frame_cache: tuple | None = None  # (frame index, outputs, bytes)
        self._per_address: dict[str, int] = {}  # event-loop thread only
        self._connections: set = set()
        self._sessions: set[_Session] = set()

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

    def stop(self, timeout: float = 1.0) -> None:
        """Close every connection (code 1001) and stop; within about ``timeout`` seconds even
        when clients do not answer (their connections are cut)."""
        for session in list(self._sessions):
            session.close()  # no frame callback into an event loop that is going away
        if self._aloop is not None and self._stopping is not None:
            self._grace = 0.5 * timeout
            _call_soon(self._aloop, self._stopping.set)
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
        self._stopping = asyncio.Event()
        self._ready.set()
        await self._stopping.wait()
        self._server.close(close_connections=True)
        try:
            await asyncio.wait_for(asyncio.shield(self._server.wait_closed()), self._grace)
        except TimeoutError:  # a client that does not take its close frame: cut it
            for ws in list(self._connections):
                ws.transport.abort()
            await self._server.wait_closed()

    async def _close(self, ws, code: int, reason: str) -> None:
        """Close ``ws`` with ``code`` and ``reason``; cut it if the handshake does not finish in
        :data:`CLOSE_TIMEOUT` (a client that does not read never takes the close frame)."""
        from websockets.exceptions import ConnectionClosed

        try:
            await asyncio.wait_for(ws.close(code, reason), CLOSE_TIMEOUT)
        except ConnectionClosed:
            pass
        except TimeoutError:
            ws.transport.abort()

    # ---------------------------------------------------------------------------- sessions
    def _reject(self, reason: str) -> None:
        self.stats.rejected += 1
        self.stats.last_rejection = reason
        log.info("native client rejected: %s", reason)

    async def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        self.stats.connections += 1
        address = str(ws.remote_address[0]) if ws.remote_address else ""
        self._per_address[address] = self._per_address.get(address, 0) + 1
        self._connections.add(ws)
        session = None
        try:
            if self._per_address[address] > self.max_per_address:
                raise _Closing(
                    p.CLOSE_TOO_MANY,
                    f"too many connections from this address (max {self.max_per_address})",
                )
            if self.stats.clients >= self.max_clients:
                raise _Closing(p.CLOSE_TOO_MANY, f"too many clients (max {self.max_clients})")
            hello = await self._hello(ws)
            self.stats.clients += 1
            session = _Session(self, ws, hello)
            self._sessions.add(session)
            await session.run()
        except _Closing as exc:
            self._reject(exc.reason)
            if exc.code == p.CLOSE_TOO_SLOW:
                self.stats.slow_drops += 1
            await self._close(ws, exc.code, exc.reason)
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
            self._connections.discard(ws)
            self._per_address[address] -= 1
            if not self._per_address[address]:
                del self._per_address[address]
            if session is not None:
                session.close()
                self._sessions.discard(session)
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
            raise _Closing(p.CLOSE_WRONG_VERSION, _version_reason(hello.protocol))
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


def _version_reason(version: int) -> str:
    """The close reason for a client of another protocol version (at most 120 bytes)."""
    if version < p.PROTOCOL_VERSION:
        return (
            f"protocol version {version} is too old: this server speaks {p.PROTOCOL_VERSION} "
            "(frames carry positions only); upgrade the client"
        )
    return f"protocol version {version} not supported (server speaks {p.PROTOCOL_VERSION})"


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
