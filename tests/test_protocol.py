"""The native-client wire protocol: round trips, raw little-endian arrays, strict rejection."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from softbody_server import protocol as p


def _topology(n: int = 5) -> p.Topology:
    rng = np.random.default_rng(0)
    return p.Topology(
        version=3,
        rest_positions=rng.random((n, 3)),
        alive=np.ones(n, np.uint8),
        cells=np.arange(8, dtype=np.int32).reshape(1, 8) % n,
        springs=np.array([[0, 1], [1, 2]]),
        mesh_rest=rng.random((4, 3)).astype(np.float32),
        faces=np.array([[0, 1, 2], [1, 2, 3]], np.int32),
        cell_size=0.25,
    )


def _raw(header: dict, payload: bytes = b"") -> bytes:
    head = json.dumps(header).encode()
    return struct.pack("<I", len(head)) + head + b"\0" * ((-len(head)) % 4) + payload


def test_every_message_round_trips():
    topo = _topology()
    samples = [
        p.Hello(protocol=p.PROTOCOL_VERSION, token="s3cret", rate=30.0, outputs=("mesh",)),
        p.Subscribe(rate=10.0, outputs=("positions", "spring_stress")),
        p.LocalForce(indices=np.array([4, 1]), direction=(0.0, 0.0, -1.0), strength=2.5),
        p.Grab(indices=np.array([4, 1]), target=(0.5, 1.0, -0.25)),
        p.ClearLocalForce(),
        p.GlobalForce(force=(0.0, -1.0, 0.0)),
        p.Cut(indices=np.array([], np.int32)),
        p.SetParams(changes={"stiffness": 800.0, "integrator": "verlet"}),
        p.Reload(source="bunny", resolution=12),
        p.Ping(id=7, client_time=12.5),
        p.Welcome(protocol=1, server="0.1.0", params={"dt": 0.01}, textures={"marble": 64}),
        topo,
        p.Frame(seq=9, time=0.09, topology_version=3, positions=topo.rest_positions),
        p.Params(
            params={"stiffness": 800.0, "gravity": [0.0, -9.81, 0.0]},
            push_strength=2.1,
            push_max=21.0,
        ),  # fmt: skip
        p.Notice(level="error", message="stiffness must be positive"),
        p.Pong(id=7, client_time=12.5, server_time=1.0, seq=9),
    ]
    assert {type(m) for m in samples} == set(p.MESSAGES.values())
    for message in samples:
        back = p.decode(p.encode(message), sender=message.sender)
        assert type(back) is type(message)
        for f in back.__dataclass_fields__:
            a, b = getattr(message, f), getattr(back, f)
            if isinstance(a, np.ndarray):
                assert b.dtype.str in ("<f4", "<i4", "|u1")
                np.testing.assert_array_equal(b, a.astype(b.dtype))
            else:
                assert a == b or (isinstance(a, tuple) and tuple(a) == tuple(b)), f


def test_arrays_travel_as_raw_little_endian_buffers_not_lists():
    pos = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]])
    data = p.encode(p.Frame(seq=1, time=0.0, topology_version=1, positions=pos))
    (head_len,) = struct.unpack_from("<I", data)
    header = json.loads(data[4 : 4 + head_len])
    assert header["_arrays"] == [["positions", "<f4", [2, 3]]]
    assert "positions" not in header
    start = 4 + head_len + (-head_len) % 4
    assert data[start:] == pos.astype("<f4").tobytes()
    assert len(data) % 4 == 0


def test_decoded_arrays_are_zero_copy_views():
    data = p.encode(p.Cut(indices=np.arange(1000)))
    cut = p.decode(data)
    assert not cut.indices.flags.writeable
    assert cut.indices.base is not None


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", "shorter"),
        (b"\xff\xff\xff\xff{}", "header length"),
        (struct.pack("<I", 3) + b"{x}", "not valid JSON"),
        (_raw([1, 2]), "not a JSON object"),
        (_raw({"type": "launch_missiles"}), "unknown message type"),
        (_raw({"type": "hello"}), "missing field 'protocol'"),
        (_raw({"type": "hello", "protocol": "1"}), "must be an integer"),
        (_raw({"type": "hello", "protocol": 1, "evil": 1}), "unknown field"),
        (_raw({"type": "hello", "protocol": 1, "outputs": ["pixels"]}), "unknown output"),
        (_raw({"type": "global_force", "force": [0, 1]}), "list of 3 numbers"),
        (_raw({"type": "local_force", "direction": [0, 0, 1], "strength": 1.0}), "missing"),
        (
            _raw({"type": "cut", "_arrays": [["indices", "<f4", [1]]]}, b"\0" * 4),
            "expected '<i4'",
        ),
        (
            _raw({"type": "cut", "_arrays": [["indices", "<i4", [10]]]}, b"\0" * 4),
            "runs past the end",
        ),
        (
            _raw({"type": "cut", "_arrays": [["indices", "<i4", [1]]]}, b"\0" * 12),
            "arrays need",
        ),
        (_raw({"type": "cut", "_arrays": [["indices", "<i4", [2, 2]]]}, b"\0" * 16), "shape"),
        (_raw({"type": "cut", "_arrays": [["indices", "<i4", [-1]]]}), "malformed array"),
        (_raw({"type": "cut", "_arrays": [["indices", "<i4", [2**40]]]}), "runs past"),
        (_raw({"type": "cut", "_arrays": [["indices", "<i4", [10**30]]]}), "64-bit range"),
        (_raw({"type": "cut", "_arrays": "x"}), "'_arrays' must be a list"),
    ],
)
def test_malformed_messages_are_rejected_with_a_reason(data, reason):
    with pytest.raises(p.ProtocolError, match=reason):
        p.decode(data)


def test_text_messages_and_nan_are_rejected():
    with pytest.raises(p.ProtocolError, match="binary"):
        p.decode('{"type": "hello"}')
    with pytest.raises(p.ProtocolError, match="finite"):
        p.decode(_raw({"type": "local_force", "direction": [0, 0, 1], "strength": 1e999}))


def test_sender_restricts_the_accepted_types():
    data = p.encode(p.Notice(level="info", message="hi"))
    with pytest.raises(p.ProtocolError, match="not sent by a client"):
        p.decode(data, sender="client")


def test_topology_indices_are_checked():
    topo = _topology()
    topo.springs = np.array([[0, 99]])
    with pytest.raises(p.ProtocolError, match="springs index out of range"):
        p.decode(p.encode(topo))


def test_encode_refuses_wrong_shapes():
    with pytest.raises(p.ProtocolError, match=r"expected \(n,3\)"):
        p.encode(p.Frame(seq=1, time=0.0, topology_version=1, positions=np.zeros((4, 2))))
