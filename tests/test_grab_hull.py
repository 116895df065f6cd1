"""The browser's drag target: the lattice hull, not the skinned palette parts.

three.js raycasts every draggable node on every pointer event, skinning each vertex on the CPU
for a skinned mesh; on the default bunny that delayed a click by 250-1000 ms in chromium
(``server/viewer/grab_hull.py``). Checked here: the hull of a block of cells is exactly its
surface; on the bunny the palette parts are not draggable, the hull is, with a small fraction
of the mesh's triangles, and it encloses the mesh and follows the body's pose and particles.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_skinned_stream import _frame, bunny  # noqa: F401, F811 - the fixture

pytestmark = pytest.mark.slow


def test_the_hull_of_a_block_is_its_surface():
    from softbody_server.server.viewer.grab_hull import hull_faces

    n = 3  # a 3x3x3 block of cells on a 4x4x4 grid of particles
    idx = np.arange(64).reshape(4, 4, 4)  # [x, y, z]
    cells = np.array([[idx[i + (c & 1), j + (c >> 1 & 1), k + (c >> 2 & 1)] for c in range(8)]
                      for i in range(n) for j in range(n) for k in range(n)])  # fmt: skip
    alive = np.ones(64, bool)
    tris = hull_faces(cells, alive)
    assert len(tris) == 2 * 6 * n * n
    on_surface = {int(v) for v in idx.ravel() if 0 in np.argwhere(idx == v)[0] % 3}
    assert set(np.unique(tris).tolist()) == on_surface  # the 56 outer particles, no inner one
    alive[idx[0, 0, 0]] = False  # a cut corner: its cell goes, the faces behind it show
    assert len(hull_faces(cells, alive)) == len(tris)  # 3 faces gone, 3 inner ones shown


def test_only_the_hull_is_draggable_and_it_follows_the_body(bunny):  # noqa: F811
    import viser

    from softbody_server.runtime import commands
    from softbody_server.server.viewer import skinned

    sim, topo, parts, server = bunny
    sim.reset()
    nodes = skinned.SkinnedMeshNodes(server.scene, lambda e: None, lambda t: parts, opacity=None)
    nodes.create(_frame(sim, topo, 0))
    assert all(not h._impl.drag_cb for h in nodes.handles)  # no raycast on the parts
    hull = nodes.hull
    assert nodes.drag_handles == hull.handles and all(h._impl.drag_cb for h in hull.handles)
    hull_tris = sum(len(h.faces) for h in hull.handles)
    assert 0 < hull_tris <= len(topo.faces) / 20  # 676 against 34,148 on the bunny
    corners = np.vstack([h.vertices for h in hull.handles])  # it encloses the mesh
    assert np.all(corners.min(0) <= topo.rest_vertices.min(0) + 1e-6)
    assert np.all(corners.max(0) >= topo.rest_vertices.max(0) - 1e-6)
    sim.set_params(gravity=(0.0, 0.0, 0.0))
    commands.apply(commands.SetGlobalForce(np.array([0.0, 3.0, 0.0])), sim)  # lift it
    for i in range(1, 40):
        sim.step()
        f = _frame(sim, topo, i)
        nodes.prepare(f)
        nodes.update(f)
    # what the browser shows of the hull: its bones in the node's frame, the frame's pose
    r = viser.transforms.SO3(np.asarray(hull.frame.wxyz, np.float64)).as_matrix()
    t = np.asarray(hull.frame.position, np.float64)
    p = np.asarray(sim.positions, np.float64)
    for h, ids in zip(hull.handles, hull.bones, strict=True):
        bones = np.array([b.position for b in h.bones], np.float64)
        shown = bones @ r.T + t
        assert np.abs(shown - p[ids]).max() <= hull.step + 1e-5
    assert t[1] > 0.01  # the node pose carried the lift
