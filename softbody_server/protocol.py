"""The native-client wire protocol: one module, used by both ends, versioned.

Every message is one binary WebSocket message: a JSON header with the scalar fields, then the
arrays as raw little-endian bytes (the framing, :func:`encode` and :func:`decode`:
:mod:`softbody_server.protocol_codec`). Arrays never travel as JSON lists. :func:`decode` checks
the framing, the message type, every field's type, every array's dtype and shape against the
message class's declaration, and raises :class:`ProtocolError` on anything else.

A session (details message by message in ``docs/protocol.md``)::

    client                                  server
    Hello(protocol, token, rate, outputs) →
                                          ← Welcome(protocol, params, ...)
                                          ← Topology(version=1, ...)
                                          ← Params(params, push_strength, push_max)
                                          ← Frame(seq, ...)   at min(rate, server rate) Hz
    LocalForce / Grab / ClearLocalForce /
    GlobalForce / Cut / SetParams /
    Reload / Subscribe / Ping       →
                                          ← Topology(version=2, ...) after a cut/reload
                                          ← Params(...) after any viewer changed one
                                          ← Notice(level, message)   a rejected command
                                          ← Pong(...)

A connection that sends anything but a valid ``Hello`` first, a wrong protocol version, a wrong
token, a malformed or an oversized message is closed with one of the ``CLOSE_*`` codes below and
a one-line reason; the server and the other connections carry on.

Decoding is strict (an unknown field is an error), so bump :data:`PROTOCOL_VERSION` on **any**
change to a message; mismatched ends then refuse each other at ``Hello`` with a clear reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from softbody_server import protocol_codec as _codec
from softbody_server.protocol_codec import (  # noqa: F401 - part of this module's interface
    INT_LIMIT,
    MAX_DICT_LIST,
    MAX_HEADER,
    ProtocolError,
    array,
    scalar,
)

#: Version 2: frames carry particle data only; the topology carries the mesh's attachment to
#: the lattice and the client embeds the mesh itself (version 1 sent the embedded mesh in
#: every frame); the server sends :class:`Params` when a live parameter changes.
PROTOCOL_VERSION = 2

#: Default TCP port of the native-client endpoint (``softbody serve --native-port``).
DEFAULT_PORT = 8765

#: Largest message a server accepts from a client [bytes] (a cut of 2M particle indices fits).
MAX_CLIENT_MESSAGE = 8 * 1024 * 1024
#: Largest message a client accepts from a server [bytes] (topology of big meshes).
MAX_SERVER_MESSAGE = 512 * 1024 * 1024
#: Seconds a new connection has to send its ``Hello``.
HELLO_TIMEOUT = 5.0
#: Highest frame rate a client may ask for [Hz].
MAX_RATE = 240.0

# WebSocket close codes (4000-4999 are for applications; 1009 is the standard "too big").
CLOSE_NORMAL = 1000
CLOSE_TOO_BIG = 1009
CLOSE_MALFORMED = 4400
CLOSE_UNAUTHENTICATED = 4401
CLOSE_HELLO_TIMEOUT = 4408
CLOSE_WRONG_VERSION = 4426
CLOSE_TOO_MANY = 4429
CLOSE_TOO_SLOW = 4430
CLOSE_SERVER_ERROR = 4500

#: Outputs a client may subscribe to (``Hello.outputs`` / ``Subscribe.outputs``).
OUTPUTS = ("positions", "particle_stress", "spring_stress", "mesh")

_codec.OUTPUTS = OUTPUTS


# ---------------------------------------------------------------------------------- messages
@dataclass
class Message:
    """Base of every message; ``type`` is its name on the wire."""

    type: ClassVar[str] = ""
    #: which end sends it: "client" or "server"
    sender: ClassVar[str] = ""


# client → server ---------------------------------------------------------------------------
@dataclass
class Hello(Message):
    """First message of every connection. ``protocol`` must equal :data:`PROTOCOL_VERSION`;
    ``token`` must match the server's (``""`` when the server runs without one); ``rate`` [Hz]
    is the frame rate wanted (capped by the server's step rate); ``outputs`` what each frame
    carries (subset of :data:`OUTPUTS`)."""

    type: ClassVar[str] = "hello"
    sender: ClassVar[str] = "client"
    protocol: int = scalar("int")
    token: str = scalar("str", "")
    rate: float = scalar("float", 60.0)
    outputs: tuple = scalar("outputs", ("positions", "particle_stress"))
    client: str = scalar("str", "")


@dataclass
class Subscribe(Message):
    """Change the frame rate [Hz] and the outputs a frame carries (e.g. on a render-mode
    switch)."""

    type: ClassVar[str] = "subscribe"
    sender: ClassVar[str] = "client"
    rate: float = scalar("float", 60.0)
    outputs: tuple = scalar("outputs", ("positions", "particle_stress"))


@dataclass
class LocalForce(Message):
    """Apply ``strength`` [N] along the unit vector of ``direction`` to each particle in
    ``indices`` ``(n,) int32``; replaces the previous local force. An empty ``indices`` clears
    it."""

    type: ClassVar[str] = "local_force"
    sender: ClassVar[str] = "client"
    indices: np.ndarray = array("<i4", (None,))
    direction: tuple = scalar("vec3")
    strength: float = scalar("float")


@dataclass
class Grab(Message):
    """Pull the particles ``indices`` ``(n,) int32`` towards ``target`` [m] by a damped spring
    (a mouse drag; ``runtime.commands.Grab`` says which spring); replaces the local force. Sent
    once per drawn frame while the drag lasts, then ``ClearLocalForce``."""

    type: ClassVar[str] = "grab"
    sender: ClassVar[str] = "client"
    indices: np.ndarray = array("<i4", (None,))
    target: tuple = scalar("vec3")


@dataclass
class ClearLocalForce(Message):
    """Remove the local force (key released)."""

    type: ClassVar[str] = "clear_local_force"
    sender: ClassVar[str] = "client"


@dataclass
class GlobalForce(Message):
    """Set the force applied to every particle, ``force`` [N] per particle; (0,0,0) removes
    it."""

    type: ClassVar[str] = "global_force"
    sender: ClassVar[str] = "client"
    force: tuple = scalar("vec3")


@dataclass
class Cut(Message):
    """Remove the particles ``indices`` ``(n,) int32`` (and their springs and cells). Indices
    stay stable; the server answers with a new :class:`Topology`."""

    type: ClassVar[str] = "cut"
    sender: ClassVar[str] = "client"
    indices: np.ndarray = array("<i4", (None,))


@dataclass
class SetParams(Message):
    """Change live parameters, ``changes`` = {name: value} as ``Simulator.set_params`` takes
    them (e.g. ``{"stiffness": 800.0}``). A rejected change is answered by a :class:`Notice`
    and leaves every parameter as it was."""

    type: ClassVar[str] = "set_params"
    sender: ClassVar[str] = "client"
    changes: dict = scalar("dict")


@dataclass
class Reload(Message):
    """Rebuild the body: ``source`` a bundled mesh or scene name (``None`` = the current body;
    the server refuses other names, so a client cannot make it open files), ``resolution`` the
    lattice cells along the longest side (``None`` = the builder's default)."""

    type: ClassVar[str] = "reload"
    sender: ClassVar[str] = "client"
    source: str | None = scalar("opt_str", None)
    resolution: int | None = scalar("opt_int", None)


@dataclass
class Ping(Message):
    """Ask for a :class:`Pong`; ``client_time`` [s] is echoed back (round-trip latency)."""

    type: ClassVar[str] = "ping"
    sender: ClassVar[str] = "client"
    id: int = scalar("int", 0)
    client_time: float = scalar("float", 0.0)


# server → client ---------------------------------------------------------------------------
@dataclass
class Welcome(Message):
    """Answer to a valid :class:`Hello`: the server's protocol and package version, its step
    rate [Hz], the current live parameters and the names of its volume textures (the client
    makes the same ones with ``softbody_server.textures``)."""

    type: ClassVar[str] = "welcome"
    sender: ClassVar[str] = "server"
    protocol: int = scalar("int")
    server: str = scalar("str", "")
    rate: float = scalar("float", 100.0)
    params: dict = scalar("dict", {})
    textures: dict = scalar("dict", {})
    source: str = scalar("str", "")


@dataclass
class Topology(Message):
    """What changes only on a cut, a neighbourhood change or a reload; sent after
    :class:`Welcome` and again whenever ``version`` (``Simulator.topology_version``) changes.

    - ``rest_positions (P,3) float32`` [m] undeformed particle positions
    - ``alive (P,) uint8`` 1 for a particle still in the body
    - ``cells (C,8) int32`` particle indices of each remaining cell (corner c = dx+2dy+4dz)
    - ``springs (S,2) int32`` particle index pairs; a frame's ``spring_stress`` follows this
      order
    - ``mesh_rest (V,3) float32`` [m] undeformed mesh vertices = 3D texture coordinates
    - ``faces (F,3) int32`` visible mesh triangles (indices into the mesh vertices)
    - ``obstacle_vertices (N,3) float32`` [m], ``obstacle_faces (M,3) int32``,
      ``obstacle_owner (N,) int32``: the scene's obstacles' surfaces at t = 0 and the obstacle
      of each vertex (absent without obstacles; a frame's ``obstacle_offsets`` moves them)
    - the mesh's attachment to the lattice (version 2; the client embeds the mesh from a
      frame's ``positions``, see ``softbody_server.runtime.attachment``): ``embedding``
      "trilinear" or "corner" ("" without a mesh), ``mesh_corners (V,8) int32`` the particles
      at the 8 corners of each vertex's cell, ``mesh_coords (V,3) float32`` its local
      coordinates in the cell (cell edges from corner 0), ``mesh_normals_rest (V,3) float32``
      its rest unit normal
    """

    type: ClassVar[str] = "topology"
    sender: ClassVar[str] = "server"
    version: int = scalar("int")
    rest_positions: np.ndarray = array("<f4", (None, 3))
    alive: np.ndarray = array("|u1", (None,))
    cells: np.ndarray = array("<i4", (None, 8))
    springs: np.ndarray = array("<i4", (None, 2))
    mesh_rest: np.ndarray = array("<f4", (None, 3))
    faces: np.ndarray = array("<i4", (None, 3))
    cell_size: float = scalar("float", 0.0)
    embedding: str = scalar("str", "")
    mesh_corners: np.ndarray | None = array("<i4", (None, 8), optional=True)
    mesh_coords: np.ndarray | None = array("<f4", (None, 3), optional=True)
    mesh_normals_rest: np.ndarray | None = array("<f4", (None, 3), optional=True)
    obstacle_vertices: np.ndarray | None = array("<f4", (None, 3), optional=True)
    obstacle_faces: np.ndarray | None = array("<i4", (None, 3), optional=True)
    obstacle_owner: np.ndarray | None = array("<i4", (None,), optional=True)

    def check(self) -> None:
        """Cross-array consistency (sizes and index ranges); raises :class:`ProtocolError`."""
        p = len(self.rest_positions)
        if len(self.alive) != p:
            raise ProtocolError("topology: alive and rest_positions differ in length")
        for name, idx, n in (
            ("cells", self.cells, p),
            ("springs", self.springs, p),
            ("faces", self.faces, len(self.mesh_rest)),
        ):
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise ProtocolError(f"topology: {name} index out of range")
        parts = (self.obstacle_vertices, self.obstacle_faces, self.obstacle_owner)
        if any(a is not None for a in parts):
            if any(a is None for a in parts) or len(parts[2]) != len(parts[0]):
                raise ProtocolError("topology: obstacle arrays incomplete or of unequal length")
            f = parts[1]
            if f.size and (f.min() < 0 or f.max() >= len(parts[0])):
                raise ProtocolError("topology: obstacle_faces index out of range")
            if parts[2].size and parts[2].min() < 0:
                raise ProtocolError("topology: obstacle_owner index out of range")
        self._check_attachment(p)

    def _check_attachment(self, p: int) -> None:
        given = [
            a is not None for a in (self.mesh_corners, self.mesh_coords, self.mesh_normals_rest)
        ]
        if not any(given):
            return
        if not all(given) or self.embedding not in ("trilinear", "corner"):
            raise ProtocolError("topology: an attachment needs its embedding and all 3 arrays")
        v = len(self.mesh_rest)
        if not len(self.mesh_corners) == len(self.mesh_coords) == len(self.mesh_normals_rest) == v:
            raise ProtocolError("topology: the attachment's arrays and mesh_rest differ in length")
        c = self.mesh_corners
        if c.size and (c.min() < 0 or c.max() >= p):
            raise ProtocolError("topology: mesh_corners index out of range")
        if not np.isfinite(self.mesh_coords).all():
            raise ProtocolError("topology: mesh_coords must be finite")


@dataclass
class Frame(Message):
    """One published simulation state. ``seq`` counts the server's steps, ``time`` [s] is the
    simulated time, ``topology_version`` the topology it belongs to (a client drops frames
    whose version differs from its topology's). Only the outputs the client subscribed to are
    present (a client that subscribes to ``mesh`` gets ``positions`` and embeds the mesh itself
    from the topology's attachment; version 1 sent the mesh's vertices and normals here):

    - ``positions (P,3) float32`` [m]
    - ``particle_stress (P,) float32`` (0 at rest, 1 = very red)
    - ``spring_stress (S,) float32`` in the topology's spring order
    - ``obstacle_offsets (K,3) float32`` [m] each obstacle's displacement from its topology
      pose (sent whenever the topology has obstacles)
    """

    type: ClassVar[str] = "frame"
    sender: ClassVar[str] = "server"
    seq: int = scalar("int")
    time: float = scalar("float")
    topology_version: int = scalar("int")
    paused: bool = scalar("bool", False)
    step_ms: float = scalar("float", 0.0)
    last_command: int = scalar("int", 0)
    positions: np.ndarray | None = array("<f4", (None, 3), optional=True)
    particle_stress: np.ndarray | None = array("<f4", (None,), optional=True)
    spring_stress: np.ndarray | None = array("<f4", (None,), optional=True)
    obstacle_offsets: np.ndarray | None = array("<f4", (None, 3), optional=True)


@dataclass
class Params(Message):
    """The live parameters (``params``, as in :class:`Welcome`), sent before the first frame
    and again whenever one changes, whoever changed it (a browser's panel, another native
    client, this one), so every viewer's panel shows the shared values. ``push_strength``
    [N per particle]: the push/pull strength the server sets from the current body (its
    mass, stiffness and cell size; the browser's default), ``push_max`` the top of the
    strength slider's range (``runtime.push.SLIDER_RANGE`` times it, as the browser's); 0 when
    the server has none."""

    type: ClassVar[str] = "params"
    sender: ClassVar[str] = "server"
    params: dict = scalar("dict", {})
    push_strength: float = scalar("float", 0.0)
    push_max: float = scalar("float", 0.0)


@dataclass
class Notice(Message):
    """Something for the user: ``level`` "info" or "error" (a rejected command, a watchdog
    event), ``message`` one line."""

    type: ClassVar[str] = "notice"
    sender: ClassVar[str] = "server"
    level: str = scalar("str", "info")
    message: str = scalar("str", "")


@dataclass
class Pong(Message):
    """Answer to :class:`Ping`: its ``id`` and ``client_time``, the server's wall clock [s] and
    the ``seq`` of the latest frame when the ping arrived."""

    type: ClassVar[str] = "pong"
    sender: ClassVar[str] = "server"
    id: int = scalar("int", 0)
    client_time: float = scalar("float", 0.0)
    server_time: float = scalar("float", 0.0)
    seq: int = scalar("int", 0)


MESSAGES: dict[str, type[Message]] = {
    cls.type: cls
    for cls in (
        Hello,
        Subscribe,
        LocalForce,
        Grab,
        ClearLocalForce,
        GlobalForce,
        Cut,
        SetParams,
        Reload,
        Ping,
        Welcome,
        Topology,
        Frame,
        Params,
        Notice,
        Pong,
    )
}


def encode(message: Message) -> bytes:
    """Serialise ``message`` to one binary WebSocket payload (layout in
    :mod:`~softbody_server.protocol_codec`). Arrays are converted to the declared dtype (so
    float64 positions may be passed); a shape that does not match raises :class:`ProtocolError`.
    """
    return _codec.encode(message)


def decode(data: bytes | bytearray | memoryview, *, sender: str | None = None) -> Message:
    """Parse one payload made by :func:`encode`; raises :class:`ProtocolError` on anything that
    does not follow the protocol. ``sender`` ("client"/"server") restricts the message types
    accepted (a server decodes with ``sender="client"``)."""
    return _codec.decode(data, MESSAGES, sender=sender)
