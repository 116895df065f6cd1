"""The attachment viewers embed the mesh from (native protocol 2, the browser's skinned mesh).

- :class:`Embedder` (numpy) gives the compiled kernel's vertices and normals, to float32
  rounding, on a deformed bunny, in both embedding modes;
- :func:`tet_weights` (4 particles and weights per vertex) reproduces the rest mesh and any
  affine deformation exactly, and its weights sum to one;
- a protocol-2 frame for a mesh client carries the positions only: the bytes per frame fall by
  the mesh's share.
"""

from __future__ import annotations

import numpy as np
import pytest

from softbody_server import protocol as p
from softbody_server.runtime import attachment as A
from softbody_server.runtime.frames import embedded_parts, topology_of


@pytest.fixture(scope="module", params=["trilinear", "corner"])
def deformed(request):
    """A bunny whose lattice is deformed non-affinely (a bump and a twist)."""
    from softbody_server.physics.simulator import Simulator

    sim = Simulator.from_mesh("bunny", resolution=6, embedding=request.param)
    x = np.array(sim.model.rest_positions, np.float64)
    rng = np.random.default_rng(1)
    twisted = x.copy()
    angle = 0.4 * x[:, 1]
    twisted[:, 0] = 0.5 + (x[:, 0] - 0.5) * np.cos(angle) - (x[:, 2] - 0.5) * np.sin(angle)
    twisted[:, 2] = 0.5 + (x[:, 0] - 0.5) * np.sin(angle) + (x[:, 2] - 0.5) * np.cos(angle)
    twisted += rng.normal(0.0, 0.01, x.shape)
    sim.set_state(positions=twisted)
    return sim


def test_numpy_embedding_matches_the_kernel(deformed):
    sim = deformed
    att = A.of_parts(embedded_parts(sim), len(sim.rest_vertices))
    assert att.mode == sim.skin.parts[0].embedding.mode
    vertices, normals = A.Embedder(att)(sim.positions)
    want_v, want_n = sim.mesh_vertices()
    assert np.abs(vertices - want_v).max() < 2e-6
    assert np.abs(normals - want_n).max() < 2e-5
    assert np.abs(vertices - sim.rest_vertices).max() > 0.01  # it really is deformed


def test_tet_weights_are_exact_at_rest_and_for_affine_maps(deformed):
    sim = deformed
    att = A.of_parts(embedded_parts(sim), len(sim.rest_vertices))
    particles, w = A.tet_weights(att)
    assert particles.shape == w.shape == (len(sim.rest_vertices), 4)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)
    rest = np.asarray(sim.model.rest_positions, np.float64)
    got = A.tet_embed(particles, w, rest)
    assert np.abs(got - sim.rest_vertices).max() < 1e-5
    m = np.array([[1.1, 0.2, 0.0], [-0.1, 0.9, 0.3], [0.05, 0.0, 1.2]])
    affine = rest @ m.T + np.array([0.3, -0.2, 0.1])
    want = np.asarray(sim.rest_vertices, np.float64) @ m.T + np.array([0.3, -0.2, 0.1])
    assert np.abs(A.tet_embed(particles, w, affine) - want).max() < 1e-5
    # every vertex uses 4 distinct corner particles of its own cell
    corners = np.asarray(att.corners)
    assert all(np.isin(particles[v], corners[v]).all() for v in range(0, len(w), 97))


def test_protocol_2_frames_carry_positions_only():
    from softbody_server.runtime.builder import default_builder
    from softbody_server.runtime.frames import Frame, LazyMesh, LoopStats
    from softbody_server.runtime.wire import frame_message, topology_message

    sim = default_builder("bunny", resolution=10)
    topo = topology_of(sim, 1)
    frame = Frame(
        index=1,
        sim_time=0.0,
        wall_time=0.0,
        topology=topo,
        stats=LoopStats(),
        positions=np.asarray(sim.positions, np.float32),
        mesh=LazyMesh.of(sim),
    )
    data = p.encode(frame_message(frame, ("mesh",)))
    assert len(data) < 12 * len(topo.rest_positions) + 400  # positions and a small header
    message = p.decode(p.encode(topology_message(topo)), sender="server")
    assert message.embedding == "trilinear"
    vertices, _ = A.Embedder(
        A.Attachment(
            message.embedding, message.mesh_corners, message.mesh_coords, message.mesh_normals_rest
        )
    )(p.decode(data, sender="server").positions)
    assert np.abs(vertices - frame.mesh_vertices).max() < 2e-6


def test_a_topology_with_a_bad_attachment_is_refused():
    from softbody_server.runtime.builder import default_builder
    from softbody_server.runtime.wire import topology_message

    message = topology_message(topology_of(default_builder("cube", resolution=3), 1))
    corners = np.array(message.mesh_corners)
    corners[0, 0] = len(message.rest_positions)
    message.mesh_corners = corners
    with pytest.raises(p.ProtocolError, match="mesh_corners index out of range"):
        p.decode(p.encode(message), sender="server")
    message.mesh_corners = None
    with pytest.raises(p.ProtocolError, match="needs its embedding and all 3 arrays"):
        p.decode(p.encode(message), sender="server")
