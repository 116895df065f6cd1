"""The native-client wire protocol: one module, used by both ends, versioned.

Every message is one binary WebSocket message laid out as::

    offset 0   uint32 little-endian  header_length  (bytes of UTF-8 JSON that follow)
    offset 4   header: JSON object   {"type": "<name>", <scalar fields>..., "_arrays": [...]}
    ...        zero padding to a multiple of 4 bytes
    ...        array payloads, in the order of "_arrays", each padded to a multiple of 4 bytes

``"_arrays"`` lists ``[name, dtype, shape]`` for every array field that is present; dtypes are
little-endian ``"<f4"`` (float32), ``"<i4"`` (int32) or ``"|u1"`` (uint8). Arrays never travel as
JSON lists. :func:`encode` and :func:`decode` are the only ways in and out; :func:`decode` checks
the framing, the message type, every field's type, every array's dtype and shape against the
message class's declaration, and raises :class:`ProtocolError` on anything else. Decoded arrays
are read-only views into the received bytes (no copy).

A session (details message by message in ``docs/protocol.md``)::

    client                                  server
    Hello(protocol, token, rate, outputs) →
                                          ← Welcome(protocol, params, ...)
                                          ← Topology(version=1, ...)
                                          ← Frame(seq, ...)   at min(rate, server rate) Hz
    LocalForce / Grab / ClearLocalForce /
    GlobalForce / Cut / SetParams /
    Reload / Subscribe / Ping       →
                                          ← Topology(version=2, ...) after a cut/reload
                                          ← Notice(level, message)   a rejected command
                                          ← Pong(...)

A connection that sends anything but a valid ``Hello`` first, a wrong protocol version, a wrong
token, a malformed or an oversized message is closed with one of the ``CLOSE_*`` codes below and
a one-line reason; the server and the other connections carry on.

Decoding is strict (an unknown field is an error), so bump :data:`PROTOCOL_VERSION` on **any**
change to a message; mismatched ends then refuse each other at ``Hello`` with a clear reason.
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

PROTOCOL_VERSION = 1

#: Default TCP port of the native-client endpoint (``softbody serve --native-port``).
DEFAULT_PORT = 8765

#: Largest message a server accepts from a client [bytes] (a cut of 2M particle indices fits).
MAX_CLIENT_MESSAGE = 8 * 1024 * 1024
#: Largest message a client accepts from a server [bytes] (topology of big meshes).
MAX_SERVER_MESSAGE = 512 * 1024 * 1024
#: Largest JSON header [bytes]; the header holds only scalars, the arrays follow it.
MAX_HEADER = 64 * 1024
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

#: Integers in a header are 64-bit signed; a larger one (it would also overflow a float field)
#: makes the message malformed.
INT_LIMIT = 2**63
#: A ``dict`` field's values are scalars or flat lists of at most this many scalars.
MAX_DICT_LIST = 64

_DTYPES = {"<f4": np.dtype("<f4"), "<i4": np.dtype("<i4"), "|u1": np.dtype("|u1")}
_HEADER_LEN = struct.Struct("<I")


class ProtocolError(ValueError):
    """A message that does not follow this protocol (framing, type, field or array)."""


# ----------------------------------------------------------------------------------- fields
def _array(dtype: str, shape: tuple, *, optional: bool = False) -> Any:
    """Declare an array field: ``dtype`` in ``_DTYPES``, ``shape`` with ``None`` for any size."""
    meta = {"array": (dtype, shape), "optional": optional}
    if optional:
        return field(default=None, metadata=meta)
    return field(metadata=meta)


def _scalar(kind: str, default: Any = dataclasses.MISSING) -> Any:
    """Declare a JSON field of ``kind``: int, float, str, bool, vec3, dict, outputs, opt_str,
    opt_int."""
    if default is dataclasses.MISSING:
        return field(metadata={"kind": kind})
    if isinstance(default, (list, dict, tuple)):
        return field(default_factory=lambda d=default: type(d)(d), metadata={"kind": kind})
    return field(default=default, metadata={"kind": kind})


def _check_scalar(name: str, kind: str, value: Any) -> Any:
    """Validate (and normalise) one JSON field; raises :class:`ProtocolError`."""
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProtocolError(f"field {name!r} must be an integer")
        return value
    if kind == "opt_int":
        return None if value is None else _check_scalar(name, "int", value)
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProtocolError(f"field {name!r} must be a number")
        if not math.isfinite(value):
            raise ProtocolError(f"field {name!r} must be finite")
        return float(value)
    if kind == "str":
        if not isinstance(value, str):
            raise ProtocolError(f"field {name!r} must be a string")
        return value
    if kind == "opt_str":
        return None if value is None else _check_scalar(name, "str", value)
    if kind == "bool":
        if not isinstance(value, bool):
            raise ProtocolError(f"field {name!r} must be true or false")
        return value
    if kind == "vec3":
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            raise ProtocolError(f"field {name!r} must be a list of 3 numbers")
        return tuple(_check_scalar(name, "float", v) for v in value)
    if kind == "dict":
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise ProtocolError(f"field {name!r} must be an object with string keys")
        for key, v in value.items():
            if isinstance(v, list) and len(v) <= MAX_DICT_LIST:
                if all(_is_json_scalar(x) for x in v):
                    continue
            elif _is_json_scalar(v):
                continue
            raise ProtocolError(
                f"field {name!r}: value of {key[:40]!r} must be a scalar or a flat list of at "
                f"most {MAX_DICT_LIST} scalars"
            )
        return dict(value)
    if kind == "outputs":
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ProtocolError(f"field {name!r} must be a list of strings")
        unknown = [v for v in value if v not in OUTPUTS]
        if unknown:
            raise ProtocolError(f"field {name!r}: unknown output {unknown[0]!r}")
        return tuple(value)
    raise AssertionError(kind)  # a bug in a declaration, not in a message


def _is_json_scalar(value: Any) -> bool:
    return value is None or isinstance(value, (str, int, float))  # bool is an int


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
    protocol: int = _scalar("int")
    token: str = _scalar("str", "")
    rate: float = _scalar("float", 60.0)
    outputs: tuple = _scalar("outputs", ("positions", "particle_stress"))
    client: str = _scalar("str", "")


@dataclass
class Subscribe(Message):
    """Change the frame rate [Hz] and the outputs a frame carries (e.g. on a render-mode
    switch)."""

    type: ClassVar[str] = "subscribe"
    sender: ClassVar[str] = "client"
    rate: float = _scalar("float", 60.0)
    outputs: tuple = _scalar("outputs", ("positions", "particle_stress"))


@dataclass
class LocalForce(Message):
    """Apply ``strength`` [N] along the unit vector of ``direction`` to each particle in
    ``indices`` ``(n,) int32``; replaces the previous local force. An empty ``indices`` clears
    it."""

    type: ClassVar[str] = "local_force"
    sender: ClassVar[str] = "client"
    indices: np.ndarray = _array("<i4", (None,))
    direction: tuple = _scalar("vec3")
    strength: float = _scalar("float")


@dataclass
class Grab(Message):
    """Pull the particles ``indices`` ``(n,) int32`` towards ``target`` [m] by a damped spring
    (a mouse drag; ``runtime.commands.Grab`` says which spring); replaces the local force. Sent
    once per drawn frame while the drag lasts, then ``ClearLocalForce``."""

    type: ClassVar[str] = "grab"
    sender: ClassVar[str] = "client"
    indices: np.ndarray = _array("<i4", (None,))
    target: tuple = _scalar("vec3")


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
    force: tuple = _scalar("vec3")


@dataclass
class Cut(Message):
    """Remove the particles ``indices`` ``(n,) int32`` (and their springs and cells). Indices
    stay stable; the server answers with a new :class:`Topology`."""

    type: ClassVar[str] = "cut"
    sender: ClassVar[str] = "client"
    indices: np.ndarray = _array("<i4", (None,))


@dataclass
class SetParams(Message):
    """Change live parameters, ``changes`` = {name: value} as ``Simulator.set_params`` takes
    them (e.g. ``{"stiffness": 800.0}``). A rejected change is answered by a :class:`Notice`
    and leaves every parameter as it was."""

    type: ClassVar[str] = "set_params"
    sender: ClassVar[str] = "client"
    changes: dict = _scalar("dict")


@dataclass
class Reload(Message):
    """Rebuild the body: ``source`` a bundled mesh or scene name (``None`` = the current body;
    the server refuses other names, so a client cannot make it open files), ``resolution`` the
    lattice cells along the longest side (``None`` = the builder's default)."""

    type: ClassVar[str] = "reload"
    sender: ClassVar[str] = "client"
    source: str | None = _scalar("opt_str", None)
    resolution: int | None = _scalar("opt_int", None)


@dataclass
class Ping(Message):
    """Ask for a :class:`Pong`; ``client_time`` [s] is echoed back (round-trip latency)."""

    type: ClassVar[str] = "ping"
    sender: ClassVar[str] = "client"
    id: int = _scalar("int", 0)
    client_time: float = _scalar("float", 0.0)


# server → client ---------------------------------------------------------------------------
@dataclass
class Welcome(Message):
    """Answer to a valid :class:`Hello`: the server's protocol and package version, its step
    rate [Hz], the current live parameters and the names of its volume textures (the client
    makes the same ones with ``softbody_server.textures``)."""

    type: ClassVar[str] = "welcome"
    sender: ClassVar[str] = "server"
    protocol: int = _scalar("int")
    server: str = _scalar("str", "")
    rate: float = _scalar("float", 100.0)
    params: dict = _scalar("dict", {})
    textures: dict = _scalar("dict", {})
    source: str = _scalar("str", "")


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
    """

    type: ClassVar[str] = "topology"
    sender: ClassVar[str] = "server"
    version: int = _scalar("int")
    rest_positions: np.ndarray = _array("<f4", (None, 3))
    alive: np.ndarray = _array("|u1", (None,))
    cells: np.ndarray = _array("<i4", (None, 8))
    springs: np.ndarray = _array("<i4", (None, 2))
    mesh_rest: np.ndarray = _array("<f4", (None, 3))
    faces: np.ndarray = _array("<i4", (None, 3))
    cell_size: float = _scalar("float", 0.0)
    obstacle_vertices: np.ndarray | None = _array("<f4", (None, 3), optional=True)
    obstacle_faces: np.ndarray | None = _array("<i4", (None, 3), optional=True)
    obstacle_owner: np.ndarray | None = _array("<i4", (None,), optional=True)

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


@dataclass
class Frame(Message):
    """One published simulation state. ``seq`` counts the server's steps, ``time`` [s] is the
    simulated time, ``topology_version`` the topology it belongs to (a client drops frames
    whose version differs from its topology's). Only the outputs the client subscribed to are
    present:

    - ``positions (P,3) float32`` [m]
    - ``particle_stress (P,) float32`` (0 at rest, 1 = very red)
    - ``spring_stress (S,) float32`` in the topology's spring order
    - ``mesh_vertices (V,3) float32`` [m] and ``mesh_normals (V,3) float32`` (unit)
    - ``obstacle_offsets (K,3) float32`` [m] each obstacle's displacement from its topology
      pose (sent whenever the topology has obstacles)
    """

    type: ClassVar[str] = "frame"
    sender: ClassVar[str] = "server"
    seq: int = _scalar("int")
    time: float = _scalar("float")
    topology_version: int = _scalar("int")
    paused: bool = _scalar("bool", False)
    step_ms: float = _scalar("float", 0.0)
    last_command: int = _scalar("int", 0)
    positions: np.ndarray | None = _array("<f4", (None, 3), optional=True)
    particle_stress: np.ndarray | None = _array("<f4", (None,), optional=True)
    spring_stress: np.ndarray | None = _array("<f4", (None,), optional=True)
    mesh_vertices: np.ndarray | None = _array("<f4", (None, 3), optional=True)
    mesh_normals: np.ndarray | None = _array("<f4", (None, 3), optional=True)
    obstacle_offsets: np.ndarray | None = _array("<f4", (None, 3), optional=True)


@dataclass
class Notice(Message):
    """Something for the user: ``level`` "info" or "error" (a rejected command, a watchdog
    event), ``message`` one line."""

    type: ClassVar[str] = "notice"
    sender: ClassVar[str] = "server"
    level: str = _scalar("str", "info")
    message: str = _scalar("str", "")


@dataclass
class Pong(Message):
    """Answer to :class:`Ping`: its ``id`` and ``client_time``, the server's wall clock [s] and
    the ``seq`` of the latest frame when the ping arrived."""

    type: ClassVar[str] = "pong"
    sender: ClassVar[str] = "server"
    id: int = _scalar("int", 0)
    client_time: float = _scalar("float", 0.0)
    server_time: float = _scalar("float", 0.0)
    seq: int = _scalar("int", 0)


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
        Notice,
        Pong,
    )
}


# ------------------------------------------------------------------------------ encode/decode
def _pad(n: int) -> int:
    return (-n) % 4


def encode(message: Message) -> bytes:
    """Serialise ``message`` to one binary WebSocket payload (layout in the module docstring).

    Arrays are converted to the declared dtype (so float64 positions may be passed); a shape
    that does not match the declaration raises :class:`ProtocolError`.
    """
    header: dict[str, Any] = {"type": message.type}
    arrays: list[np.ndarray] = []
    specs: list[list] = []
    for f in dataclasses.fields(message):
        value = getattr(message, f.name)
        if "array" in f.metadata:
            if value is None:
                if not f.metadata["optional"]:
                    raise ProtocolError(f"{message.type}: array {f.name!r} is required")
                continue
            dtype, shape = f.metadata["array"]
            arr = np.ascontiguousarray(value, dtype=_DTYPES[dtype])
            _check_shape(message.type, f.name, arr.shape, shape)
            arrays.append(arr)
            specs.append([f.name, dtype, list(arr.shape)])
        else:
            value = _check_scalar(f.name, f.metadata["kind"], value)
            header[f.name] = list(value) if isinstance(value, tuple) else value
    header["_arrays"] = specs
    head = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    if len(head) > MAX_HEADER:
        raise ProtocolError(f"{message.type}: header of {len(head)} bytes is too big")
    parts = [_HEADER_LEN.pack(len(head)), head, b"\0" * _pad(len(head))]
    for arr in arrays:
        parts.append(arr.tobytes())
        parts.append(b"\0" * _pad(arr.nbytes))
    return b"".join(parts)


def _check_shape(mtype: str, name: str, got: tuple, want: tuple) -> None:
    if len(got) != len(want) or any(
        w is not None and g != w for g, w in zip(got, want, strict=True)
    ):
        want_s = "(" + ",".join("n" if w is None else str(w) for w in want) + ")"
        raise ProtocolError(f"{mtype}: array {name!r} has shape {tuple(got)}, expected {want_s}")


def _parse_int(text: str) -> int:
    # a digit count first: int() of a huge literal is slow (and limited to 4300 digits)
    if len(text) > 20 or not -INT_LIMIT <= (value := int(text)) < INT_LIMIT:
        shown = text if len(text) <= 24 else text[:21] + "..."
        raise ProtocolError(f"integer {shown} is out of the 64-bit range")
    return value


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        shown = text if len(text) <= 24 else text[:21] + "..."
        raise ProtocolError(f"number {shown} is not finite (out of the float range)")
    return value


def _parse_constant(name: str) -> float:
    raise ProtocolError(f"{name} is not a finite number (nor valid JSON)")


def _parse_header(raw: bytes) -> Any:
    """The JSON header; every failure (not UTF-8 or JSON, too deep, a number out of range) is a
    :class:`ProtocolError`."""
    try:
        return json.loads(
            raw.decode("utf-8"),
            parse_int=_parse_int,
            parse_float=_parse_float,
            parse_constant=_parse_constant,
        )
    except ProtocolError:
        raise
    except RecursionError:
        raise ProtocolError("header is nested too deeply") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise ProtocolError(f"header is not valid JSON ({exc.__class__.__name__})") from None


def decode(data: bytes | bytearray | memoryview, *, sender: str | None = None) -> Message:
    """Parse one payload made by :func:`encode`; raises :class:`ProtocolError` on anything that
    does not follow the protocol. ``sender`` ("client"/"server") restricts the message types
    accepted (a server decodes with ``sender="client"``)."""
    if isinstance(data, str):
        raise ProtocolError("text message; this protocol uses binary messages")
    try:
        buf = memoryview(data).cast("B")
    except TypeError:
        raise ProtocolError(f"a message is bytes, not {type(data).__name__}") from None
    if len(buf) < 4:
        raise ProtocolError("message shorter than its 4-byte header length")
    (head_len,) = _HEADER_LEN.unpack_from(buf, 0)
    if head_len > MAX_HEADER or 4 + head_len > len(buf):
        raise ProtocolError(f"header length {head_len} is invalid for a {len(buf)}-byte message")
    header = _parse_header(bytes(buf[4 : 4 + head_len]))
    if not isinstance(header, dict):
        raise ProtocolError("header is not a JSON object")
    mtype = header.pop("type", None)
    cls = MESSAGES.get(mtype) if isinstance(mtype, str) else None
    if cls is None:
        shown = mtype[:40] if isinstance(mtype, str) else type(mtype).__name__
        raise ProtocolError(f"unknown message type {shown!r}")
    if sender is not None and cls.sender != sender:
        raise ProtocolError(f"message {mtype!r} is not sent by a {sender}")
    specs = header.pop("_arrays", [])
    if not isinstance(specs, list):
        raise ProtocolError("'_arrays' must be a list")

    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for name, value in header.items():
        f = fields.get(name)
        if f is None or "array" in f.metadata:
            raise ProtocolError(f"{mtype}: unknown field {name[:40]!r}")
        kwargs[name] = _check_scalar(name, f.metadata["kind"], value)

    offset = 4 + head_len + _pad(head_len)
    for spec in specs:
        if (
            not isinstance(spec, list)
            or len(spec) != 3
            or not isinstance(spec[0], str)
            or not isinstance(spec[2], list)
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in spec[2])
        ):
            raise ProtocolError(f"{mtype}: malformed array entry in '_arrays'")
        name, dtype, shape = spec
        f = fields.get(name)
        if f is None or "array" not in f.metadata:
            raise ProtocolError(f"{mtype}: unknown array {name[:40]!r}")
        if name in kwargs:
            raise ProtocolError(f"{mtype}: array {name!r} given twice")
        want_dtype, want_shape = f.metadata["array"]
        if dtype != want_dtype:
            shown = dtype[:20] if isinstance(dtype, str) else type(dtype).__name__
            raise ProtocolError(
                f"{mtype}: array {name!r} has dtype {shown!r}, expected {want_dtype!r}"
            )
        _check_shape(mtype, name, tuple(shape), want_shape)
        count = math.prod(shape)
        nbytes = count * _DTYPES[dtype].itemsize
        if offset + nbytes > len(buf):
            raise ProtocolError(f"{mtype}: array {name!r} runs past the end of the message")
        arr = np.frombuffer(buf, dtype=_DTYPES[dtype], count=count, offset=offset)
        kwargs[name] = arr.reshape(shape)
        offset += nbytes + _pad(nbytes)
    if offset != len(buf):
        raise ProtocolError(f"{mtype}: payload is {len(buf)} bytes, its arrays need {offset}")

    missing = [
        name
        for name, f in fields.items()
        if name not in kwargs
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ProtocolError(f"{mtype}: missing field {missing[0]!r}")
    message = cls(**kwargs)
    if isinstance(message, Topology):
        message.check()
    return message
