"""The scene's obstacles in the browser: one viser mesh node per ``[[obstacles]]`` entry.

The viewer reads them only through frames: the topology carries each obstacle's surface at
t = 0 (``obstacle_vertices`` / ``obstacle_faces`` / ``obstacle_owner``, tessellated by
:meth:`physics.obstacles.ObstacleSet.surface`), a frame its displacement now
(``obstacle_offsets``), which becomes the node's position, so a moving obstacle moves with the
frames and a static one is sent once. The nodes are made again only when the obstacles change
(a reload), not on a cut.
"""

from __future__ import annotations

import logging

import numpy as np

from softbody_server.runtime.frames import Frame

log = logging.getLogger("softbody.server")

COLOUR = (92, 128, 168)
"""Obstacles are drawn in this slate blue [0-255], flat shaded (the native client too)."""
OPACITY = 1.0


class ObstacleNodes:
    """The viser nodes of the current topology's obstacles (``/obstacles/<k>``)."""

    def __init__(self, scene) -> None:
        self.scene = scene
        self.handles: list = []
        self._key: tuple | None = None  # identity of the drawn surface arrays
        self._offsets: np.ndarray | None = None

    def apply(self, frame: Frame) -> int:
        """Create the nodes for a new obstacle set, move them to the frame's offsets; returns
        the array bytes handed to viser."""
        topo = frame.topology
        verts, faces, owner = topo.obstacle_vertices, topo.obstacle_faces, topo.obstacle_owner
        key = (id(verts), id(faces), len(verts))
        nbytes = 0
        if key != self._key:
            self.remove()
            self._key = key
            count = int(owner.max()) + 1 if len(owner) else 0
            fowner = owner[faces[:, 0]] if len(faces) else np.zeros(0, np.int32)
            for k in range(count):
                ids = np.flatnonzero(owner == k)
                if len(ids) == 0:
                    continue
                local = np.full(len(verts), -1, np.int64)
                local[ids] = np.arange(len(ids))
                f = local[faces[fowner == k]].astype(np.uint32)
                self.handles.append(
                    self.scene.add_mesh_simple(
                        f"/obstacles/{k}",
                        vertices=np.asarray(verts[ids], np.float32),
                        faces=f,
                        color=COLOUR,
                        opacity=OPACITY,
                        flat_shading=True,
                        side="double",
                    )
                )
                nbytes += verts[ids].nbytes + f.nbytes
        offsets = frame.obstacle_offsets
        if offsets is not None and self.handles:
            offsets = np.asarray(offsets, np.float32)
            if self._offsets is None or not np.array_equal(offsets, self._offsets):
                for k, handle in enumerate(self.handles):
                    if k < len(offsets):
                        handle.position = tuple(float(x) for x in offsets[k])
                self._offsets = offsets.copy()
                nbytes += offsets.nbytes
        return nbytes

    def positions(self) -> list[tuple[float, float, float]]:
        """Each obstacle node's position [m] (tests)."""
        return [tuple(float(x) for x in h.position) for h in self.handles]

    def remove(self) -> None:
        for handle in self.handles:
            try:
                handle.remove()
            except Exception:  # a node viser already dropped (server stopping)
                log.warning("could not remove obstacle node %s", handle.name, exc_info=True)
        self.handles = []
        self._key = None
        self._offsets = None
