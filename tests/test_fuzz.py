"""Property-based tests (hypothesis) of what reads untrusted input: the native protocol decoder
and the scene parser.

Each property: any input gives a valid object or the one error type (``ProtocolError`` /
``UserError``), never another exception, within a bounded time. The number of examples per run
is bounded (``FUZZ``: the whole file takes well under a minute on 2 cores;
``SOFTBODY_FUZZ_EXAMPLES=5000`` searches longer); hypothesis keeps no example database here, so
every CI run searches afresh.
"""

from __future__ import annotations

import json
import math
import os
import struct
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from softbody_server import protocol as p
from softbody_server.errors import UserError

FUZZ = settings(
    max_examples=int(os.environ.get("SOFTBODY_FUZZ_EXAMPLES", "200")),
    deadline=1000,  # ms per example; the decoder and the parser take well under 10 ms
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
#: the bound on one decode / one scene parse [s] (generous: a shared, loaded CI machine)
MAX_SECONDS = 0.5


# ---------------------------------------------------------------------------------- protocol
def _frame(header: bytes, payload: bytes = b"", *, length: int | None = None) -> bytes:
    """A message as ``encode`` lays it out: length, header, padding, payload."""
    n = len(header) if length is None else length
    return struct.pack("<I", n) + header + b"\0" * ((-len(header)) % 4) + payload


def _decodes_or_refuses(data: bytes, sender: str | None = None) -> p.Message | None:
    t0 = time.perf_counter()
    try:
        message = p.decode(data, sender=sender)
    except p.ProtocolError as exc:
        assert str(exc) and "\n" not in str(exc)  # one line for the close reason
        message = None
    assert time.perf_counter() - t0 < MAX_SECONDS
    if message is not None:
        assert isinstance(message, p.Message) and message.type in p.MESSAGES
    return message


DEEP = b"[" * 20_000 + b"]" * 20_000


@FUZZ
@given(st.binary(max_size=4096))
@example(b"")
@example(_frame(DEEP))
@example(_frame(b'{"type":"ping","client_time":' + str(10**400).encode() + b',"_arrays":[]}'))
def test_decoder_any_bytes(data):
    _decodes_or_refuses(data)
    _decodes_or_refuses(data, sender="client")


json_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20)
)
json_values = st.recursive(
    json_scalars,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=10), inner),
    max_leaves=20,
)


@st.composite
def headers(draw) -> tuple[bytes, bytes]:
    """A JSON header that is often nearly right: a real message type, its own field names (and
    strangers) with any JSON values, an ``_arrays`` list of plausible or odd entries; then a
    payload of the size those arrays need, or not."""
    mtype = draw(st.sampled_from(sorted(p.MESSAGES)) | st.text(max_size=12) | json_values)
    header: dict = {"type": mtype}
    cls = p.MESSAGES.get(mtype) if isinstance(mtype, str) else None
    names = [f.name for f in cls.__dataclass_fields__.values()] if cls else []
    for name in draw(st.lists(st.sampled_from(names + ["x", "_arrays", "type"]), max_size=8)):
        header[name] = draw(json_values)
    nbytes = 0
    if draw(st.booleans()):
        specs = []
        for _ in range(draw(st.integers(0, 3))):
            shape = draw(st.lists(st.integers(0, 6) | st.integers(), min_size=0, max_size=3))
            dtype = draw(st.sampled_from(["<f4", "<i4", "|u1", "<f8"]) | json_values)
            specs.append([draw(st.sampled_from(names + ["z"])), dtype, shape])
            if all(isinstance(n, int) and 0 <= n <= 6 for n in shape):
                nbytes += math.prod(shape) * 4
        header["_arrays"] = specs
    text = json.dumps(header, allow_nan=draw(st.booleans()))
    payload = draw(st.binary(min_size=nbytes, max_size=nbytes) | st.binary(max_size=64))
    return text.encode(), payload


@FUZZ
@given(headers(), st.sampled_from([None, 0, 1, 3]))
def test_decoder_any_json_header(header_payload, length_error):
    header, payload = header_payload
    length = None if length_error is None else len(header) + length_error
    _decodes_or_refuses(_frame(header, payload, length=length))
    _decodes_or_refuses(_frame(header, payload, length=length), sender="client")


valid_messages = st.one_of(
    st.builds(
        p.Ping,
        id=st.integers(-(2**63), 2**63 - 1),
        client_time=st.floats(allow_nan=False, allow_infinity=False),
    ),
    st.builds(
        p.SetParams,
        changes=st.dictionaries(
            st.text(max_size=12),
            st.floats(allow_nan=False, allow_infinity=False)
            | st.integers(-(2**63), 2**63 - 1)
            | st.text(max_size=12)
            | st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=3),
            max_size=4,
        ),
    ),
    st.builds(
        p.LocalForce,
        indices=st.lists(st.integers(-(2**31), 2**31 - 1), max_size=40).map(
            lambda v: np.array(v, np.int32)
        ),
        direction=st.tuples(*[st.floats(-1e30, 1e30)] * 3),
        strength=st.floats(-1e30, 1e30),
    ),
    st.builds(p.Reload, source=st.none() | st.text(max_size=20), resolution=st.none()),
)


@FUZZ
@given(valid_messages, st.data())
def test_decoder_round_trip_and_mutations(message, data):
    """What ``encode`` makes decodes to the same message; any byte of it changed, dropped or
    added gives that message, another valid one, or a ProtocolError."""
    wire = p.encode(message)
    back = p.decode(wire, sender="client")
    assert type(back) is type(message)
    for f in message.__dataclass_fields__:
        a, b = getattr(message, f), getattr(back, f)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)
        else:
            assert a == b or (isinstance(a, tuple) and tuple(b) == a)
    mutated = bytearray(wire)
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, max(0, len(mutated) - 1)))
        op = data.draw(st.sampled_from(["flip", "drop", "insert"]))
        if op == "flip" and mutated:
            mutated[i] ^= data.draw(st.integers(1, 255))
        elif op == "drop" and mutated:
            del mutated[i]
        else:
            mutated.insert(i, data.draw(st.integers(0, 255)))
    _decodes_or_refuses(bytes(mutated), sender="client")


@pytest.mark.parametrize(
    "header, problem",
    [
        (DEEP, "nested too deeply"),
        (b'{"type":"hello","protocol":1,"x":' + DEEP + b"}", "nested too deeply"),
        (b'{"type":"ping","client_time":' + str(10**400).encode() + b"}", "64-bit range"),
        (b'{"type":"set_params","changes":{"stiffness":' + str(10**400).encode() + b"}}", "64-bit"),
        (b'{"type":"set_params","changes":{"stiffness":1e999}}', "float range"),
        (b'{"type":"set_params","changes":{"stiffness":NaN}}', "NaN"),
        (b'{"type":"set_params","changes":{"gravity":[[0, 1]]}}', "flat list"),
        (b'{"type":"ping","id":' + b"9" * 5000 + b"}", "64-bit range"),
        (b'{"type":' + b"[" * 500 + b"]" * 500 + b"}", "unknown message type"),
    ],
    ids=["deep", "deep-field", "int-float", "int-dict", "1e999", "nan", "nested", "digits", "type"],
)
def test_decoder_refuses_what_the_probe_sent(header, problem):
    """Issue 13, item 7: these escaped ``decode`` as RecursionError / OverflowError (a 4500 close
    with a traceback) or reached the simulation thread (SetParams)."""
    with pytest.raises(p.ProtocolError, match=problem):
        p.decode(_frame(header), sender="client")


def test_decoder_keeps_64_bit_integers_and_finite_floats():
    lo, hi = -(2**63), 2**63 - 1
    msg = p.decode(p.encode(p.Ping(id=hi, client_time=1e308)))
    assert msg.id == hi and msg.client_time == 1e308
    assert p.decode(p.encode(p.Ping(id=lo))).id == lo
    with pytest.raises(p.ProtocolError, match="64-bit"):
        p.decode(_frame(b'{"type":"ping","id":%d}' % (hi + 1)))


# ------------------------------------------------------------------------------------- scene
def _toml_key(key: str) -> str:
    if key and all(c.isascii() and (c.isalnum() or c in "_-") for c in key):
        return key
    return json.dumps(key)


def _toml_value(v) -> str:
    """An inline TOML value (strings as JSON-escaped basic strings, tables inline)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return {"inf": "inf", "-inf": "-inf", "nan": "nan"}.get(repr(v), repr(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise AssertionError(type(v))


def _toml(doc: dict) -> str:
    return "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in doc.items())


#: Integers, including ones no float64 can hold (``float(int)`` overflows beyond ~1.8e308).
toml_int = st.integers(-(10**400), 10**400) | st.integers(-(2**64), 2**64) | st.integers(-3, 30)
toml_float = st.floats() | st.sampled_from([0.0, -0.0, 1e-300, 5e-324, 1e308, 0.01, 0.5, 1.0])
text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)
#: Table keys, control characters included (a key with a newline once made a two-line error).
key = st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)
toml_scalar = st.booleans() | toml_int | toml_float | text
toml_any = st.recursive(
    toml_scalar,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(key, inner, max_size=4),
    max_leaves=12,
)


def _numbers(n: int):
    return st.lists(toml_int | toml_float, min_size=n, max_size=n)


SCENE_KEYS = {
    "simulation": {
        "integrator": st.sampled_from(["semi-implicit-euler", "verlet", "rk4", "implicit-euler"]),
        "dt": toml_float,
        "substeps": toml_int | st.just("auto"),
        "duration": toml_float,
        "verlet_friction": toml_float,
        "precision": st.sampled_from(["float32", "float64", "float16"]),
        "implicit_tolerance": toml_float,
        "implicit_max_iterations": toml_int,
    },
    "material": {"stiffness": toml_float, "damping": toml_float, "particle_mass": toml_float},
    "body": {
        "mesh": st.sampled_from(["cube", "bunny", "no-such.obj", "../x.obj", ""]) | text,
        "block": toml_int | _numbers(3) | st.lists(toml_int, max_size=4),
        "grid_size": toml_float,
        "resolution": toml_int,
        "neighbours": st.sampled_from([6, 18, 26]) | toml_int,
        "voxelizer": st.sampled_from(["raster", "raycast", "x"]),
        "embedding": st.sampled_from(["trilinear", "corner", "x"]),
        "size": toml_float,
        "offset": _numbers(3) | toml_any,
    },
    "effects": {
        "gravity": _numbers(3) | toml_any,
        "spring_damping": st.booleans() | toml_any,
        "drag": toml_float,
        "velocity_clamp": toml_float,
        "global_force": _numbers(3),
        "floor": st.fixed_dictionaries(
            {}, optional={"height": toml_float, "friction": toml_float, "restitution": toml_float}
        ),
    },
    "selector": {
        "above": toml_float,
        "below": toml_float,
        "box": st.lists(_numbers(3), min_size=2, max_size=2) | toml_any,
        "indices": st.lists(toml_int, max_size=4) | toml_any,
    },
}


def _table(keys: dict, *, extra=False):
    base = st.fixed_dictionaries({}, optional=keys)
    if not extra:
        return base
    return st.tuples(base, st.dictionaries(key, toml_any, max_size=1)).map(
        lambda t: {**t[0], **t[1]}
    )


selector = _table(SCENE_KEYS["selector"], extra=True)
force = st.tuples(
    selector,
    st.fixed_dictionaries(
        {}, optional={"force": _numbers(3) | toml_any, "start": toml_float, "stop": toml_float}
    ),
).map(lambda t: {**t[0], **t[1]})
scenes = st.fixed_dictionaries(
    {},
    optional={
        "name": text | toml_any,
        "simulation": _table(SCENE_KEYS["simulation"], extra=True) | toml_any,
        "material": _table(SCENE_KEYS["material"], extra=True),
        "bodies": st.lists(_table(SCENE_KEYS["body"], extra=True), max_size=3) | toml_any,
        "effects": st.tuples(
            _table(SCENE_KEYS["effects"], extra=True),
            st.fixed_dictionaries(
                {}, optional={"pins": st.lists(selector, max_size=2), "forces": st.lists(force)}
            ),
        ).map(lambda t: {**t[0], **t[1]}),
    },
)


def _loads_or_refuses(path, source: str):
    from softbody_server.scene import Scene, load_scene

    path.write_text(source, encoding="utf-8")
    t0 = time.perf_counter()
    try:
        scene = load_scene(path)
    except UserError as exc:
        assert str(exc) and "\n" not in str(exc).strip()
        scene = None
    assert time.perf_counter() - t0 < MAX_SECONDS
    if scene is not None:
        assert isinstance(scene, Scene) and scene.bodies


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    return tmp_path_factory.mktemp("scene") / "fuzz.toml"


@FUZZ
@given(scenes)
@example({"bodies": [{"block": [2, 2, 2]}]})
@example({"bodies": [{"mesh": "cube", "offset": [1e308, -1e308, 0]}]})
def test_scene_parser_any_scene_table(scene_file, doc):
    _loads_or_refuses(scene_file, _toml(doc))


@FUZZ
@given(st.text(st.characters(blacklist_categories=("Cs",)), max_size=300))
@example("bodies = [{block = 2}]\n[simulation]\ndt = 0.005\n")
@example("[[bodies]]\nmesh = 'cube'\n[[bodies]]\n")
def test_scene_parser_any_text(scene_file, source):
    _loads_or_refuses(scene_file, source)


# Inputs the first parser did not turn into a UserError (an OverflowError, a RecursionError, an
# OSError escaped); each must be one line now.
HUGE = str(10**400)


@pytest.mark.parametrize(
    "source",
    [
        f"[material]\nstiffness = {HUGE}\n[[bodies]]\nblock = 2\n",
        f"[simulation]\ndt = {HUGE}\n[[bodies]]\nblock = 2\n",
        f"[[bodies]]\nblock = 2\noffset = [{HUGE}, 0, 0]\n",
        f"[[bodies]]\nblock = 2\n[[obstacles]]\nshape = 'sphere'\ncentre = [0, 0, 0]\n"
        f"radius = {HUGE}\n",
        f"[[bodies]]\nblock = 2\n[effects.collisions]\nstiffness = {HUGE}\n",
    ],
    ids=["stiffness", "dt", "offset", "obstacle radius", "contact stiffness"],
)
def test_scene_parser_refuses_huge_integers(tmp_path, source):
    _loads_or_refuses(tmp_path / "huge.toml", source)


def test_scene_parser_refuses_deep_nesting(tmp_path):
    _loads_or_refuses(tmp_path / "deep.toml", "x = " + "[" * 100_000 + "]" * 100_000 + "\n")


def test_scene_parser_refuses_overlong_mesh_name(tmp_path):
    _loads_or_refuses(tmp_path / "long.toml", f"[[bodies]]\nmesh = '{'m' * 300}.obj'\n")


def test_scene_parser_errors_are_one_line_whatever_the_key(tmp_path):
    # found by test_scene_parser_any_scene_table: {"simulation": {"\n": []}} -> a 2-line error
    _loads_or_refuses(tmp_path / "key.toml", '[simulation]\n"a\\nb" = 1\n[[bodies]]\nblock = 2\n')
