"""Where the client's frames come from: a server over the WebSocket protocol, or in-process.

Every source exposes the same small surface to :class:`~softbody_server.client.app.ClientApp`:
``topology`` (a :class:`~softbody_server.protocol.Topology`), ``frame`` (the latest
:class:`~softbody_server.protocol.Frame`), ``poll()`` to take what arrived, the commands
(``local_force``, ``grab``, ``clear_local_force``, ``global_force``, ``cut``, ``set_params``,
``reload``, ``toggle_pause``), ``subscribe(outputs=...)``, ``notices`` and
``closed``/``close_reason``.

Frames carry particle positions (protocol version 2); when the client shows the mesh, the
source embeds it here from the topology's attachment (:class:`MeshFrame`, numpy, once per frame
drawn), so ``frame.mesh_vertices`` / ``frame.mesh_normals`` are what the renderer reads.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from softbody_server import protocol as p
from softbody_server.errors import UserError
from softbody_server.runtime.attachment import Attachment, Embedder


@dataclass
class MeshFrame:
    """A received :class:`~softbody_server.protocol.Frame` with the mesh embedded client-side
    (every other attribute is the frame's)."""

    frame: p.Frame
    mesh_vertices: np.ndarray | None = None
    mesh_normals: np.ndarray | None = None

    def __getattr__(self, name: str):
        return getattr(self.frame, name)


def embedder_for(topology: p.Topology | None) -> Embedder | None:
    """The numpy embedder of a topology's attachment (``None``: no mesh or no attachment)."""
    if topology is None or topology.mesh_corners is None or not len(topology.mesh_corners):
        return None
    return Embedder(
        Attachment(
            mode=topology.embedding,
            corners=topology.mesh_corners,
            coords=topology.mesh_coords,
            normals=topology.mesh_normals_rest,
        )
    )


class Source:
    """Base: holds the latest topology and frame; every command becomes one protocol message
    handed to :meth:`send` (which does nothing here)."""

    def __init__(self) -> None:
        self.topology: p.Topology | None = None
        self.frame: p.Frame | None = None
        self.notices: deque[str] = deque(maxlen=20)
        self.closed = False
        self.close_reason = ""
        self.outputs: tuple[str, ...] = ("positions", "particle_stress")
        self.rate = 60.0
        #: the live parameters as last known (from Welcome / the local simulator, then as set,
        #: and as the server's ``Params`` messages say: changes by any viewer)
        self.params: dict = {}
        #: [N per particle] the push strength the server set from the body and the top of its
        #: slider (``Params.push_strength`` / ``push_max``; 0: not known)
        self.push_strength = 0.0
        self.push_max = 0.0
        #: ``Params`` messages taken (tests wait on it)
        self.params_received = 0
        self._embedder: tuple[p.Topology, Embedder | None] | None = None
        #: milliseconds the last client-side embedding took
        self.embed_ms = 0.0

    def poll(self) -> None:
        """Take what arrived since the last call (called once per drawn frame)."""

    def _take_params(self, message: p.Params) -> None:
        self.params = dict(message.params)
        self.push_strength, self.push_max = message.push_strength, message.push_max
        self.params_received += 1

    def _with_mesh(self, frame: p.Frame) -> MeshFrame:
        """``frame`` with the mesh embedded from its positions, when the mesh is shown."""
        topology = self.topology
        if "mesh" not in self.outputs or frame.positions is None or topology is None:
            return MeshFrame(frame)
        if frame.topology_version != topology.version:
            return MeshFrame(frame)
        if self._embedder is None or self._embedder[0] is not topology:
            self._embedder = (topology, embedder_for(topology))
        embedder = self._embedder[1]
        if embedder is None or len(frame.positions) != len(topology.rest_positions):
            return MeshFrame(frame)
        t0 = time.perf_counter()
        vertices, normals = embedder(frame.positions)
        self.embed_ms = 1e3 * (time.perf_counter() - t0)
        return MeshFrame(frame, vertices, normals)

    def subscribe(self, *, outputs: tuple[str, ...], rate: float | None = None) -> None:
        self.outputs = tuple(outputs)
        if rate is not None:
            self.rate = rate

    def send(self, message: p.Message) -> None:
        """Deliver one command message (a subclass: to a server or to an in-process loop)."""

    def local_force(self, indices: np.ndarray, direction: np.ndarray, strength: float) -> None:
        self.send(
            p.LocalForce(
                indices=np.asarray(indices, np.int32),
                direction=tuple(float(v) for v in direction),
                strength=float(strength),
            )
        )

    def grab(self, indices: np.ndarray, target: np.ndarray) -> None:
        """Pull ``indices`` towards ``target`` [m] by the grab spring (once per frame)."""
        self.send(
            p.Grab(indices=np.asarray(indices, np.int32), target=tuple(float(v) for v in target))
        )

    def clear_local_force(self) -> None:
        self.send(p.ClearLocalForce())

    def global_force(self, force: np.ndarray) -> None:
        self.send(p.GlobalForce(force=tuple(float(v) for v in force)))

    def cut(self, indices: np.ndarray) -> None:
        self.send(p.Cut(indices=np.asarray(indices, np.int32)))

    def set_params(self, **changes) -> None:
        self.params.update(changes)
        self.send(p.SetParams(changes=changes))

    def reload(self, source: str | None = None, resolution: int | None = None) -> None:
        self.send(p.Reload(source=source, resolution=resolution))

    def toggle_pause(self) -> None:
        """Pause or resume (the native protocol has no pause message yet: in-process only)."""

    def close(self) -> None:
        self.closed = True


class StaticSource(Source):
    """A fixed topology and frame (pictures of synthetic data, renderer tests); the frame is a
    :class:`MeshFrame` when it has a mesh (``synthetic.block_body``)."""

    def __init__(self, topology: p.Topology, frame: p.Frame) -> None:
        super().__init__()
        self.topology, self.frame = topology, frame


class RemoteSource(Source):
    """A connection to ``softbody serve``'s native endpoint (``ws://HOST:PORT``).

    The handshake (Hello → Welcome) happens in the constructor and raises :class:`UserError`
    with the server's reason when it refuses; afterwards a background thread receives and
    decodes topology and frames, and :meth:`poll` hands the newest to the render loop.
    Commands are sent from the caller's thread.
    """

    def __init__(
        self,
        address: str,
        *,
        token: str = "",
        rate: float = 60.0,
        outputs: tuple[str, ...] = ("positions", "particle_stress"),
        timeout: float = 10.0,
        protocol_version: int = p.PROTOCOL_VERSION,
    ) -> None:
        super().__init__()
        from websockets.exceptions import ConnectionClosed, InvalidURI
        from websockets.sync.client import connect

        self.address = address
        self.rate, self.outputs = rate, tuple(outputs)
        uri = address if "://" in address else f"ws://{address}"
        try:
            self._ws = connect(
                uri,
                max_size=p.MAX_SERVER_MESSAGE,
                compression=None,
                open_timeout=timeout,
                close_timeout=1.0,
            )
        except InvalidURI:
            raise UserError(f"--connect {address}: not a HOST:PORT address") from None
        except (OSError, TimeoutError) as exc:
            raise UserError(f"cannot connect to {address}: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - handshake refused (HTTP status etc.)
            raise UserError(f"cannot connect to {address}: {exc}") from None
        self._ws.send(
            p.encode(
                p.Hello(
                    protocol=protocol_version,
                    token=token,
                    rate=rate,
                    outputs=self.outputs,
                    client="softbody-client",
                )
            )
        )
        try:
            welcome = p.decode(self._ws.recv(timeout=timeout), sender="server")
        except ConnectionClosed as exc:
            reason = exc.rcvd.reason if exc.rcvd is not None else "connection lost"
            raise UserError(f"server at {address} refused the connection: {reason}") from None
        except TimeoutError:
            self._ws.close()
            raise UserError(f"server at {address} did not answer the hello") from None
        if not isinstance(welcome, p.Welcome):
            self._ws.close()
            raise UserError(f"server at {address} answered {welcome.type!r}, not 'welcome'")
        self.welcome = welcome
        self.params = dict(welcome.params)
        self._lock = threading.Lock()
        self._pending_topology: p.Topology | None = None
        self._pending_frame: p.Frame | None = None
        self.frames_received = 0
        self.bytes_received = 0
        self.pongs: deque[tuple[p.Pong, float]] = deque(maxlen=100)
        self._closed_cls = ConnectionClosed
        self._thread = threading.Thread(
            target=self._receive, name="softbody-client-rx", daemon=True
        )
        self._thread.start()

    def _receive(self) -> None:
        try:
            for data in self._ws:
                message = p.decode(data, sender="server")
                self.bytes_received += len(data)
                with self._lock:
                    if isinstance(message, p.Frame):
                        self._pending_frame = message
                        self.frames_received += 1
                    elif isinstance(message, p.Topology):
                        self._pending_topology = message
                        self._pending_frame = None
                    elif isinstance(message, p.Params):
                        self._take_params(message)
                    elif isinstance(message, p.Notice):
                        self.notices.append(message.message)
                    elif isinstance(message, p.Pong):
                        self.pongs.append((message, time.perf_counter()))
        except self._closed_cls:
            pass
        except p.ProtocolError as exc:
            self.close_reason = f"bad message from the server: {exc}"
            self._ws.close(p.CLOSE_MALFORMED, str(exc)[:120])
        finally:
            rcvd = getattr(self._ws, "close_reason", None)
            if not self.close_reason and rcvd and self._ws.close_code != p.CLOSE_NORMAL:
                self.close_reason = rcvd
            self.closed = True

    def poll(self) -> None:
        with self._lock:
            if self._pending_topology is not None:
                self.topology, self._pending_topology = self._pending_topology, None
                self.frame = None
            frame, self._pending_frame = self._pending_frame, None
        if frame is not None:
            self.frame = self._with_mesh(frame)

    def wait_for(self, predicate, timeout: float = 10.0) -> bool:
        """Poll until ``predicate(self)`` is true (tests, benchmarks); False on timeout."""
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            self.poll()
            if predicate(self):
                return True
            if self.closed:
                return False
            time.sleep(0.002)
        return False

    def send(self, message: p.Message) -> None:
        if self.closed:
            return
        try:
            self._ws.send(p.encode(message))
        except self._closed_cls:
            self.closed = True

    def subscribe(self, *, outputs: tuple[str, ...], rate: float | None = None) -> None:
        super().subscribe(outputs=outputs, rate=rate)
        self.send(p.Subscribe(rate=self.rate, outputs=self.outputs))

    def ping(self, id: int = 0) -> None:  # noqa: A002 - the protocol's field name
        self.send(p.Ping(id=id, client_time=time.perf_counter()))

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._ws.close()
        self._thread.join(timeout=2.0)


class LocalSource(Source):
    """The simulation in this process: a :class:`~softbody_server.runtime.loop.SimulationLoop`
    on its own thread (fixed 100 Hz, as the server runs it), read through a subscription like
    the native endpoint does; no sockets. Commands are the same protocol messages a
    :class:`RemoteSource` sends, turned into runtime commands as the endpoint does.

    ``source``: a bundled mesh name, a mesh path or a ``.toml`` scene; ``builder`` as the
    server's (``softbody_server.runtime.builder.default_builder``); ``options`` go to it (e.g.
    ``resolution=12``).
    """

    def __init__(self, source: str = "bunny", *, builder=None, rate: float = 100.0, **options):
        super().__init__()
        from softbody_server.runtime.loop import SimulationLoop

        if builder is None:
            from softbody_server.runtime.builder import default_builder as builder
        self.source = str(source)
        self._builder = builder
        self._options = {k: v for k, v in options.items() if v is not None}
        simulator = builder(self.source, **self._options)
        self.loop = SimulationLoop(simulator, rate=rate, stream_hz=rate, log_every=0).start()
        self._sub = self.loop.subscribe(self._loop_outputs())
        self.params = dict(self.loop.params)
        self._loop_frame = None
        from softbody_server.runtime.wire import body_global_strength, params_message

        strength = params_message(self.loop.topology, self.loop.params).push_strength
        if strength > 0:  # the push and global force the browser viewer gives this body
            self.set_params(force_strength=strength)
        self.set_params(global_strength=body_global_strength(self.loop.params))

    def _loop_outputs(self) -> set[str]:
        return (set(self.outputs) - {"mesh"}) | {"positions"}  # the mesh is embedded here

    def poll(self) -> None:
        from softbody_server.runtime.wire import frame_message, params_message, topology_message

        frame = self._sub.latest()
        if frame is None or frame is self._loop_frame:
            return
        self._loop_frame = frame
        version = int(frame.topology.version)
        if self.topology is None or self.topology.version != version:
            self.topology = topology_message(frame.topology)
        key = (version, dict(frame.params))
        if key != getattr(self, "_params_key", None):  # as the endpoint sends them
            self._params_key = key
            self._take_params(params_message(frame.topology, frame.params))
        self.frame = self._with_mesh(frame_message(frame, self.outputs))

    def subscribe(self, *, outputs: tuple[str, ...], rate: float | None = None) -> None:
        super().subscribe(outputs=outputs, rate=rate)
        self._sub.outputs = self._loop_outputs()
        self._loop_frame = None

    def _report(self, future) -> None:
        def done(f) -> None:
            exc = f.exception()
            if exc is not None:
                self.notices.append(str(exc))

        future.add_done_callback(done)

    def send(self, message: p.Message) -> None:
        from softbody_server.runtime import commands

        if isinstance(message, p.Reload):
            self._reload(message.source, message.resolution)
            return
        try:
            command = commands.from_message(message)
        except UserError as exc:
            self.notices.append(str(exc))
            return
        if command is not None:
            self._report(self.loop.send(command))

    def _reload(self, source: str | None, resolution: int | None) -> None:
        from softbody_server.runtime import commands

        options = dict(self._options)
        if resolution is not None:
            options["resolution"] = int(resolution)
        chosen = source or self.source

        def build():
            return self._builder(chosen, **options)

        self._report(self.loop.send(commands.Reload(build)))

    def toggle_pause(self) -> None:
        from softbody_server.runtime import commands

        self._report(self.loop.send(commands.TogglePause()))

    def close(self) -> None:
        self.closed = True
        self._sub.close()
        self.loop.stop()
