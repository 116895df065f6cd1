"""The browser's skinned mesh shows the full-precision mesh within the tolerance, cheaply.

A real viser server and the viewer's :class:`SkinnedMeshNodes` on the default bunny (resolution
10). What a browser shows is rebuilt from the scene handles' own state, as three.js skins it:
``R (v_bind + sum_k w_k (bone_k - bind_k)) + t`` from each part's ``vertices`` (bind pose),
``skin_indices`` / ``skin_weights``, ``bone_positions`` (bind), its bones' positions and the
node's ``wxyz`` / ``position``. Over a drop, a hard push and a swing, every vertex of every frame
is within ``KEY_TOLERANCE`` (+ float32 rounding) of the physics's embedded mesh; a swinging body
sends only its node poses and a few bones; the colours are the palette's, unchanged.
"""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def bunny():
    import viser

    from softbody_server.runtime.builder import default_builder
    from softbody_server.runtime.frames import topology_of
    from softbody_server.server.viewer.palette import make_palette, split_by_palette
    from softbody_server.textures import load_texture, sample_trilinear

    sim = default_builder("bunny", resolution=10)
    topo = topology_of(sim, 1)
    colours = sample_trilinear(load_texture("marble"), topo.rest_vertices)
    parts = split_by_palette(colours, topo.faces, make_palette(colours, topo.faces))
    server = viser.ViserServer(port=0, verbose=False)
    yield sim, topo, parts, server
    server.stop()


def _frame(sim, topo, index):
    from softbody_server.runtime.frames import Frame, LazyMesh, LoopStats

    return Frame(
        index=index,
        sim_time=float(sim.time),
        wall_time=0.0,
        topology=topo,
        stats=LoopStats(),
        positions=np.asarray(sim.positions, np.float32),
        mesh=LazyMesh.of(sim),
    )


def _shown(nodes) -> np.ndarray:
    """``(R, 3)``: every chunk row (a copy of mesh vertex ``nodes.layout.row_vertex``) as a
    browser shows it, from the handles' state (three.js's skinning, inside the chunks' parent
    node)."""
    from viser import transforms

    rows = []
    for handle in nodes.chunk_handles:
        bind_v = np.asarray(handle.vertices, np.float64)
        idx = np.asarray(handle.skin_indices, np.int64)
        w = np.asarray(handle.skin_weights, np.float64)
        bind_b = np.asarray(handle.bone_positions, np.float64)
        poses = np.array([bone.position for bone in handle.bones], np.float64)
        local = bind_v + np.einsum("vk,vkd->vd", w, (poses - bind_b)[idx])
        r = transforms.SO3(np.asarray(handle.wxyz, np.float64)).as_matrix()
        rows.append(local @ r.T + np.asarray(handle.position, np.float64))
    parent = nodes.frame_node
    r = transforms.SO3(np.asarray(parent.wxyz, np.float64)).as_matrix()
    return np.concatenate(rows) @ r.T + np.asarray(parent.position, np.float64)


def _off(nodes, frame) -> np.ndarray:
    """Each row's distance from the full-precision mesh."""
    truth = np.asarray(frame.mesh_vertices, np.float64)[nodes.layout.row_vertex]
    return np.linalg.norm(_shown(nodes) - truth, axis=1)


def test_the_browser_shows_the_full_mesh_within_the_tolerance(bunny):
    from softbody_server.server.viewer import skinned

    sim, topo, parts, server = bunny
    sim.reset()
    nodes = skinned.SkinnedMeshNodes(server.scene, lambda e: None, lambda t: parts, opacity=None)
    nodes.create(_frame(sim, topo, 0))
    lay = nodes.layout
    assert len(nodes.chunk_handles) == len(lay) > len(parts.vertex_ids)  # parts split
    for handle, part in zip(nodes.chunk_handles, lay.part, strict=True):
        assert tuple(handle.color) == tuple(int(c) for c in parts.palette[part])
    # every face of every part, once, in the chunks of that part
    for i, (ids, faces) in enumerate(zip(parts.vertex_ids, parts.faces, strict=True)):
        want = np.sort(np.sort(np.asarray(ids)[faces], axis=1), axis=0)
        got = [lay.row_vertex[lay.rows(c)][lay.faces[c]] for c in np.flatnonzero(lay.part == i)]
        assert np.array_equal(np.sort(np.sort(np.concatenate(got), axis=1), axis=0), want)
    size = float(np.ptp(topo.rest_vertices, axis=0).max())
    tolerance = skinned.KEY_TOLERANCE * size + 1e-5  # + float32 vertices and bones
    worst, bones = 0.0, []
    for i in range(1, 221):
        if i == 100:  # a hard push on the top of the settled bunny
            top = np.argsort(-np.asarray(sim.positions)[:, 1])[:8]
            sim.set_local_force(top, np.array([0.0, -10.0, 0.0]))
        if i == 130:
            sim.clear_local_force()
        if i >= 170:  # then a swing
            sim.set_global_force(np.array([np.cos(i / 8), 0.4, np.sin(i / 8)]))
        sim.step()
        frame = _frame(sim, topo, i)
        before = nodes.bone_messages
        nodes.update(frame)
        if i >= 190:
            bones.append(nodes.bone_messages - before)
        worst = max(worst, float(_off(nodes, frame).max()))
    assert worst <= tolerance, f"{100 * worst / size:.4f} % of the body size"
    assert nodes.key_frames > 0  # the drop and the push needed key frames ...
    assert nodes.key_frames < 200
    moved = np.abs(np.asarray(frame.mesh_vertices) - topo.rest_vertices).max()
    assert moved > 0.05 * size  # ... and the body really moved
    # swinging: the node pose carries the motion, a few bones per frame at most
    assert np.median(bones) < 0.05 * len(nodes.layout.slot_point), np.median(bones)
    nodes.remove()


def _wire_bytes(messages) -> int:
    """The bytes of one viser websocket message carrying ``messages``, serialised as viser's
    sender does (zstd-compressed msgpack, raw binary arrays, 8-byte aligned)."""
    import msgspec
    import zstandard

    buffers = []
    serialised = tuple(m.as_serializable_dict(buffers) for m in messages)
    inner = msgspec.msgpack.encode(
        {"messages": serialised, "timestampSec": 0.0,
         "binaryBufferLengths": tuple(b.nbytes for b in buffers)}
    )  # fmt: skip
    compressed = zstandard.ZstdCompressor(level=1).compress(inner)
    return 16 + len(compressed) + sum(8 + b.nbytes for b in buffers)


def test_a_clicks_first_frame_re_sends_only_the_chunks_under_it(bunny):
    """The default click (the body-set balanced push, issue 14's visible dent) on the top of the
    settled bunny: its first frame cannot be shown through the bones where the cells under the
    click deform (the 4-weight skinning is off by ~0.45 % of the size there), so the whole mesh
    used to be re-sent (a key frame, ~350 KB on the wire: 140 ms on a 20 Mbit/s link). After
    ``boost_after(t)`` the first frame later than ``t`` re-sends only the chunks that need it
    and moves the other chunks' bones: under a third of the bytes of re-sending every chunk,
    every vertex within the tolerance, copies of a vertex within the seam tolerance. The
    frames after it are planned whole again (a wobbling body: every chunk re-sent)."""
    from softbody_server.runtime.push import pick_radius
    from softbody_server.runtime.wire import body_push_strength
    from softbody_server.server.viewer import skinned

    sim, topo, parts, server = bunny
    sim.reset()
    sim.set_global_force(np.zeros(3))  # an earlier test's swing
    for _ in range(600):  # settle on the floor
        sim.step()
        if sim.max_speed() < 0.02:
            break
    nodes = skinned.SkinnedMeshNodes(server.scene, lambda e: None, lambda t: parts, opacity=None)
    nodes.create(_frame(sim, topo, 0))
    sent = []
    queue = nodes._queue
    nodes._queue = lambda m: (sent.append(m), queue(m))
    nodes.hull.update = lambda *a, **k: None  # the hull's bones: not the mesh's bytes
    size = float(np.ptp(topo.rest_vertices, axis=0).max())
    tolerance = skinned.KEY_TOLERANCE * size + 1e-5  # + float32 vertices and bones
    x = np.asarray(sim.positions, np.float64)
    p = sim.params
    params = {"stiffness": p.stiffness, "particle_mass": p.particle_mass, "gravity": p.gravity}
    strength = body_push_strength(topo, params)
    top = x[np.argmax(x[:, 1])]
    picked = np.flatnonzero(np.linalg.norm(x - top, axis=1) <= pick_radius(sim.model.cell_size))
    sim.set_local_force(picked, np.array([0.0, -strength, 0.0]), balanced=True)
    nodes.boost_after(float(sim.time))
    nodes.update(_frame(sim, topo, 1))  # not later than the push: the boost waits
    keys, chunk_keys = nodes.key_frames, nodes.chunk_keys
    for _ in range(2):  # a frame of the 50 Hz stream
        sim.step()
    frame = _frame(sim, topo, 2)
    sent.clear()
    nodes.update(frame)
    click_bytes, keyed = _wire_bytes(sent), nodes.chunk_keys - chunk_keys
    assert nodes.key_frames == keys + 1 and nodes.key_causes["positions"] > 0
    assert 0 < keyed <= len(nodes.layout) / 3, keyed
    off = _off(nodes, frame)
    assert off.max() <= tolerance, f"{100 * off.max() / size:.4f} % of the size"
    shown = _shown(nodes)
    a, b = nodes.layout.twins.T
    assert np.linalg.norm(shown[a] - shown[b], axis=1).max() <= nodes.seam + 1e-5
    for i in range(3, 6):  # the boost is spent: the wobble re-sends every chunk again
        for _ in range(2):
            sim.step()
        sent.clear()
        frame = _frame(sim, topo, i)
        nodes.update(frame)
        assert _off(nodes, frame).max() <= tolerance
    assert nodes.chunk_keys - chunk_keys - keyed == 3 * len(nodes.layout), nodes.key_causes
    whole = _wire_bytes(sent)  # a frame re-sending every chunk (what a click's first was)
    assert 3 * click_bytes < whole, (click_bytes, whole)
    # the chunks keyed together again: the same body moved rigidly goes as the node pose alone
    # (the copies of a bone that the click's frame moved differently keep their offsets)
    from softbody_server.runtime.frames import Frame, LazyMesh, LoopStats

    shift = np.array([0.02, 0.0, -0.01], np.float32)
    moved = Frame(index=6, sim_time=float(sim.time) + 0.02, wall_time=0.0, topology=topo,
                  stats=LoopStats(), positions=frame.positions + shift,
                  mesh=LazyMesh(frame.mesh_vertices + shift, frame.mesh_normals))  # fmt: skip
    keys, messages = nodes.key_frames, nodes.bone_messages
    nodes.update(moved)
    assert nodes.key_frames == keys and nodes.bone_messages - messages < 50, nodes.key_causes
    assert _off(nodes, moved).max() <= tolerance
    sim.clear_local_force()
    nodes.remove()


def test_quantum_is_a_power_of_two_below_the_tolerance():
    from softbody_server.server.viewer import skinned

    for size in (0.01, 1.0, 37.0):
        q = skinned.quantum(size)
        assert q <= size / 2**skinned.QUANTUM_BITS < 2 * q
        assert np.log2(q) == int(np.log2(q))
