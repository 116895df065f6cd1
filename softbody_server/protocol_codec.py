"""Encoding and decoding of :mod:`softbody_server.protocol` messages (the framing).

Every message is one binary WebSocket message laid out as::

    offset 0   uint32 little-endian  header_length  (bytes of UTF-8 JSON that follow)
    offset 4   header: JSON object   {"type": "<name>", <scalar fields>..., "_arrays": [...]}
    ...        zero padding to a multiple of 4 bytes
    ...        array payloads, in the order of "_arrays", each padded to a multiple of 4 bytes

``"_arrays"`` lists ``[name, dtype, shape]`` for every array field that is present; dtypes are
little-endian ``"<f4"`` (float32), ``"<i4"`` (int32) or ``"|u1"`` (uint8). A message class
declares its fields with :func:`array` and :func:`scalar`; :func:`encode` and :func:`decode` check
every field's type and every array's dtype and shape against that declaration and raise
:class:`ProtocolError` on anything else. Decoded arrays are read-only views into the received
bytes (no copy). A decoded message with a ``check()`` method (cross-field consistency) is
checked before it is returned.
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from dataclasses import field
from typing import Any

import numpy as np

#: Largest JSON header [bytes]; the header holds only scalars, the arrays follow it.
MAX_HEADER = 64 * 1024
#: Integers in a header are 64-bit signed; a larger one (it would also overflow a float field)
#: makes the message malformed.
INT_LIMIT = 2**63
#: A ``dict`` field's values are scalars or flat lists of at most this many scalars.
MAX_DICT_LIST = 64

_DTYPES = {"<f4": np.dtype("<f4"), "<i4": np.dtype("<i4"), "|u1": np.dtype("|u1")}
_HEADER_LEN = struct.Struct("<I")


class ProtocolError(ValueError):
    """A message that does not follow this protocol (framing, type, field or array)."""


def array(dtype: str, shape: tuple, *, optional: bool = False) -> Any:
    """Declare an array field: ``dtype`` in ``_DTYPES``, ``shape`` with ``None`` for any size."""
    meta = {"array": (dtype, shape), "optional": optional}
    if optional:
        return field(default=None, metadata=meta)
    return field(metadata=meta)


def scalar(kind: str, default: Any = dataclasses.MISSING) -> Any:
    """Declare a JSON field of ``kind``: int, float, str, bool, vec3, dict, outputs, opt_str,
    opt_int."""
    if default is dataclasses.MISSING:
        return field(metadata={"kind": kind})
    if isinstance(default, (list, dict, tuple)):
        return field(default_factory=lambda d=default: type(d)(d), metadata={"kind": kind})
    return field(default=default, metadata={"kind": kind})


#: Outputs an ``outputs`` field may name (set by :mod:`softbody_server.protocol`).
OUTPUTS: tuple[str, ...] = ()


def check_scalar(name: str, kind: str, value: Any) -> Any:
    """Validate (and normalise) one JSON field; raises :class:`ProtocolError`."""
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProtocolError(f"field {name!r} must be an integer")
        return value
    if kind == "opt_int":
        return None if value is None else check_scalar(name, "int", value)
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
        return None if value is None else check_scalar(name, "str", value)
    if kind == "bool":
        if not isinstance(value, bool):
            raise ProtocolError(f"field {name!r} must be true or false")
        return value
    if kind == "vec3":
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            raise ProtocolError(f"field {name!r} must be a list of 3 numbers")
        return tuple(check_scalar(name, "float", v) for v in value)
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


def _pad(n: int) -> int:
    return (-n) % 4


def encode(message: Any) -> bytes:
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
            value = check_scalar(f.name, f.metadata["kind"], value)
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


def decode(
    data: bytes | bytearray | memoryview, messages: dict[str, type], *, sender: str | None = None
) -> Any:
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
    cls = messages.get(mtype) if isinstance(mtype, str) else None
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
        kwargs[name] = check_scalar(name, f.metadata["kind"], value)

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
    check = getattr(message, "check", None)
    if check is not None:
        check()
    return message
