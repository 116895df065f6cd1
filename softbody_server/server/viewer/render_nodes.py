"""The base of every render mode's scene nodes (``nodes``, ``skinned``): ``create`` them from a
frame, ``update`` them from later frames of the same topology, ``remove`` them."""

from __future__ import annotations

import logging
from collections.abc import Callable

from softbody_server.runtime.frames import Frame

log = logging.getLogger("softbody.server")


class RenderNodes:
    """Base: the scene nodes of one render mode."""

    outputs: frozenset[str] = frozenset()

    def __init__(self, scene, on_drag: Callable) -> None:
        self.scene = scene
        self.on_drag = on_drag
        self.handles: list = []

    def create(self, frame: Frame) -> None:
        raise NotImplementedError

    def update(self, frame: Frame) -> int:
        raise NotImplementedError

    def remove(self) -> None:
        for handle in self.handles:
            try:
                handle.remove()
            except Exception:  # a node viser already dropped (server stopping): nothing to undo
                log.warning("could not remove scene node %s", handle.name, exc_info=True)
        self.handles = []
