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


def _shown(nodes, parts) -> np.ndarray:
    """The vertices a browser shows, from the handles' state (three.js's skinning)."""
    from viser import transforms

    out = np.zeros((max(int(ids.max()) for ids in parts.vertex_ids) + 1, 3))
    for handle, ids in zip(nodes.handles, parts.vertex_ids, strict=True):
        bind_v = np.asarray(handle.vertices, np.float64)
        idx = np.asarray(handle.skin_indices, np.int64)
        w = np.asarray(handle.skin_weights, np.float64)
        bind_b = np.asarray(handle.bone_positions, np.float64)
        poses = np.array([bone.position for bone in handle.bones], np.float64)
        local = bind_v + np.einsum("vk,vkd->vd", w, (poses - bind_b)[idx])
        r = transforms.SO3(np.asarray(handle.wxyz, np.float64)).as_matrix()
        out[ids] = local @ r.T + np.asarray(handle.position, np.float64)
    return out


def test_the_browser_shows_the_full_mesh_within_the_tolerance(bunny):
    from softbody_server.server.viewer import skinned

    sim, topo, parts, server = bunny
    sim.reset()
    nodes = skinned.SkinnedMeshNodes(server.scene, lambda e: None, lambda t: parts, opacity=None)
    nodes.create(_frame(sim, topo, 0))
    assert len(nodes.handles) == len(parts.vertex_ids)
    for handle, colour in zip(nodes.handles, parts.palette, strict=True):
        assert tuple(handle.color) == tuple(int(c) for c in colour)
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
        off = np.linalg.norm(_shown(nodes, parts) - np.asarray(frame.mesh_vertices), axis=1)
        worst = max(worst, float(off.max()))
    assert worst <= tolerance, f"{100 * worst / size:.4f} % of the body size"
    assert nodes.key_frames > 0  # the drop and the push needed key frames ...
    assert nodes.key_frames < 200
    moved = np.abs(np.asarray(frame.mesh_vertices) - topo.rest_vertices).max()
    assert moved > 0.05 * size  # ... and the body really moved
    # swinging: the node pose carries the motion, a few bones per frame at most
    assert np.median(bones) < 0.05 * nodes.multiplicity.sum(), np.median(bones)
    nodes.remove()


def test_a_clicks_first_frame_goes_as_bones_not_as_a_key_frame(bunny):
    """A click (2.1 N per particle on the top of the settled bunny) moves more
    bones in its first frame by a quarter of the tolerance than ``BONE_BUDGET`` (sent that way,
    a key frame: every part's vertices, 354 KB); after ``boost_after(t)`` the first frame later
    than ``t`` goes as bone messages (up to ``CLICK_BONE_BUDGET``), within the tolerance, and
    only that one. Like every frame it sends only the bones that moved most (the coarsest of
    ``SEND_STEPS`` within the tolerance): a few times fewer messages than every bone that moved
    more than a quarter of the tolerance."""
    from softbody_server.runtime.attachment import point_positions
    from softbody_server.runtime.push import patch_count, pick_radius
    from softbody_server.server.viewer import skinned

    sim, topo, parts, server = bunny
    sim.reset()
    for _ in range(600):  # settle on the floor
        sim.step()
        if sim.max_speed() < 0.02:
            break
    nodes = skinned.SkinnedMeshNodes(server.scene, lambda e: None, lambda t: parts, opacity=None)
    nodes.create(_frame(sim, topo, 0))
    size = float(np.ptp(topo.rest_vertices, axis=0).max())
    x = np.asarray(sim.positions, np.float64)
    a = sim.model.cell_size
    p = sim.params
    # The body-set strength before clicks were balanced (0.6 of the weight over the patch,
    # 2.1 N): the balanced default (35 N, issue 14's visible dent) deforms the cells under the
    # click past what the 4-weight skinning shows within the tolerance in its first frame,
    # which is then a key frame (cause "positions") whatever the budget.
    weight = len(x) * p.particle_mass * float(np.linalg.norm(p.gravity))
    strength = round(0.6 * weight / patch_count(pick_radius(a), a), 1)
    top = x[np.argmax(x[:, 1])]
    picked = np.flatnonzero(np.linalg.norm(x - top, axis=1) <= pick_radius(a))
    sim.set_local_force(picked, np.array([0.0, -strength, 0.0]))
    nodes.boost_after(float(sim.time))
    nodes.update(_frame(sim, topo, 1))  # not later than the push: the boost waits
    keys, bones = nodes.key_frames, nodes.bone_messages
    sim.step()
    frame = _frame(sim, topo, 2)
    nodes.update(frame)
    assert nodes.key_frames == keys, nodes.key_causes
    off = np.linalg.norm(_shown(nodes, parts) - np.asarray(frame.mesh_vertices), axis=1)
    assert off.max() <= skinned.KEY_TOLERANCE * size + 1e-5
    # the bones that moved more than a quarter of the tolerance (over BONE_BUDGET): the frame
    # sends a third of them or fewer
    shown = np.concatenate([[b.position for b in h.bones] for h in nodes.handles])
    bind = np.concatenate([np.asarray(h.bone_positions, np.float64) for h in nodes.handles])
    sent = int(np.count_nonzero((shown != bind).any(axis=1)))
    assert sent == nodes.bone_messages - bones
    points = np.asarray(frame.positions, np.float64)
    r, t = skinned.rigid_fit(nodes.reference, points[nodes.alive])
    true = nodes._quantised((point_positions(nodes.groups, points) - t) @ r)
    moves = np.linalg.norm(true + nodes.offset - nodes.key_bones, axis=1)
    quarter = int(nodes.multiplicity[moves > nodes.delta].sum())
    assert quarter > skinned.BONE_BUDGET
    assert 3 * sent <= quarter, (sent, quarter)
    for i in range(3, 8):  # the boost is spent: the wobble has key frames again
        sim.step()
        nodes.update(_frame(sim, topo, i))
    assert nodes.key_frames > keys
    sim.clear_local_force()
    nodes.remove()


def test_quantum_is_a_power_of_two_below_the_tolerance():
    from softbody_server.server.viewer import skinned

    for size in (0.01, 1.0, 37.0):
        q = skinned.quantum(size)
        assert q <= size / 2**skinned.QUANTUM_BITS < 2 * q
        assert np.log2(q) == int(np.log2(q))
