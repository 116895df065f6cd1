"""The body's drag target in the browser: the lattice's outer surface, invisible and cheap to hit.

A node with a drag callback is *interactive* in viser's client: three.js raycasts it on every
pointer event (move, down, up, click) to find what the pointer is over. For a skinned mesh that
raycast skins every vertex of every triangle on the CPU (``SkinnedMesh.getVertexPosition``, 4
bone matrices each): on the default bunny's 12 skinned palette parts it took 100-400 ms per
pointer event in chromium on this machine (measured with the DevTools profiler:
``applyBoneTransform`` and ``multiplyMatrices`` were most of the page's CPU), so a click reached
the server 250-1000 ms after the press. Here the palette parts are not interactive; the drag
target is the lattice's hull (the cell faces that no other cell shares: the lattice particles
are its vertices, so it encloses the mesh within a cell), about 30 times fewer triangles, each
vertex on one bone (its particle, weight 1: one matrix per vertex). It is drawn as a fully
transparent wireframe (nothing visible; its depth is written only on its lines, after the
opaque body) and double-sided (a ray hits its near side whichever way the faces wind).

Its bones follow the particles in the body node's frame (the same rigid pose as the palette
parts, :mod:`.skinned`), sent only when a particle moved more than :data:`BONE_STEP` cells
since it was last sent: a drag needs the press point to within a cell, since the server grabs
the particles near it (:func:`~.picking.nearest_selection`).
"""

from __future__ import annotations

import numpy as np

#: a hull bone is re-sent once its particle moved this many cells (in the node's frame)
BONE_STEP = 0.1
#: triangles per skinned mesh: viser takes a dense (vertices x bones) weight matrix
CHUNK_TRIANGLES = 512

_QUAD = ((0, 0), (1, 0), (1, 1), (0, 1))


def hull_faces(cells: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """``(T, 3) int64`` particle triangles of the faces of ``cells`` ((C, 8) corner particles,
    corner ``dx + 2 dy + 4 dz``) that no other cell shares; cells with a removed corner are
    left out. Rows come in particle order (spatially coherent chunks)."""
    cells = np.asarray(cells, np.int64).reshape(-1, 8)
    if len(cells):
        cells = cells[np.asarray(alive, bool)[cells].all(axis=1)]
    quads = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        for side in (0, 1):
            corners = [(side << axis) | (du << u) | (dv << v) for du, dv in _QUAD]
            quads.append(cells[:, corners])
    quads = np.concatenate(quads) if quads else np.zeros((0, 4), np.int64)
    if not len(quads):
        return np.zeros((0, 3), np.int64)
    key = np.sort(quads, axis=1)
    _, first, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    outer = quads[np.sort(first[counts == 1])]
    outer = outer[np.argsort(outer.min(axis=1), kind="stable")]
    return np.concatenate([outer[:, [0, 1, 2]], outer[:, [0, 2, 3]]], axis=1).reshape(-1, 3)


class GrabHull:
    """The hull's skinned meshes (``/body/grab/<i>``) under one frame node (``/body/grab``)
    that carries the body's rigid pose; see the module docstring."""

    def __init__(self, scene, on_drag, cells, alive, local: np.ndarray, cell_size: float):
        """``local``: ``(P, 3)`` particle positions in the body node's frame."""
        self.handles: list = []
        self.step = BONE_STEP * max(float(cell_size), 1e-6)
        self.bone_messages = 0
        triangles = hull_faces(cells, alive)
        if not len(triangles):
            self.frame = None
            return
        self.frame = scene.add_frame("/body/grab", show_axes=False)
        self.bones: list[np.ndarray] = []
        local = np.asarray(local, np.float64)
        for i, start in enumerate(range(0, len(triangles), CHUNK_TRIANGLES)):
            chunk = triangles[start : start + CHUNK_TRIANGLES]
            ids, faces = np.unique(chunk, return_inverse=True)
            n = len(ids)
            handle = scene.add_mesh_skinned(
                f"/body/grab/{i}",
                local[ids].astype(np.float32),
                faces.reshape(-1, 3).astype(np.uint32),
                bone_wxyzs=np.tile((1.0, 0.0, 0.0, 0.0), (n, 1)),
                bone_positions=local[ids].astype(np.float32),
                skin_weights=np.eye(n, dtype=np.float32),
                opacity=0.0,
                wireframe=True,
                side="double",
                cast_shadow=False,
                receive_shadow=False,
            )
            handle.on_drag(on_drag)
            self.handles.append(handle)
            self.bones.append(ids)
        self.sent = local.copy()

    def update(self, local: np.ndarray, queue) -> int:
        """Send the bones whose particle moved more than the step (``local``: positions in the
        node's frame; ``queue``: viser's scene message queue, ``None``: the handles' setters).
        Returns the bone messages sent."""
        if not self.handles:
            return 0
        from viser._messages import SetBonePositionMessage

        local = np.asarray(local, np.float64)
        d = local - self.sent
        far = np.einsum("pd,pd->p", d, d) > self.step * self.step
        if not far.any():
            return 0
        self.sent[far] = local[far]
        count = 0
        for handle, ids in zip(self.handles, self.bones, strict=True):
            moved = np.flatnonzero(far[ids])
            for k, value in zip(moved.tolist(), local[ids[moved]].tolist(), strict=True):
                if queue is None:
                    handle.bones[k].position = value
                else:
                    queue(SetBonePositionMessage(handle.name, k, tuple(value)))
                    handle.bones[k]._impl.position[:] = value
            count += len(moved)
        self.bone_messages += count
        return count

    def all_handles(self) -> list:
        return ([self.frame] if self.frame is not None else []) + self.handles

    def remove(self) -> None:
        for handle in reversed(self.all_handles()):
            handle.remove()
        self.handles, self.frame = [], None
