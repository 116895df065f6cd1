"""The skin: the triangle meshes attached to the bodies, and how they follow the particles.

A :class:`Skin` holds, per body with a mesh, its attachment (``geometry.embedding.Embedding``,
body-local particle and cell ids) and where its vertices sit in the concatenated vertex list.
It reads the simulation only through what it is given (positions, the model's ``cell_alive``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class SkinPart:
    embedding: Any  # geometry.embedding.Embedding (body-local indices)
    particle_start: int
    particle_count: int
    cell_start: int
    vertex_start: int
    vertex_count: int
    rest_vertices: np.ndarray  # (V, 3) float64 [m], world frame
    faces: np.ndarray  # (F, 3) int32, global vertex ids


class Skin:
    """The attached meshes. ``rest_vertices (V, 3) float32`` [m]; ``faces (F, 3) int32``."""

    def __init__(self, parts: list[SkinPart]):
        self.parts = parts
        self.vertex_count = sum(p.vertex_count for p in parts)
        self.rest_vertices = (
            np.concatenate([p.rest_vertices for p in parts]).astype(np.float32)
            if parts
            else np.zeros((0, 3), np.float32)
        )
        self.faces = (
            np.concatenate([p.faces for p in parts]) if parts else np.zeros((0, 3), np.int32)
        )

    def embed(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Deformed mesh for particle ``positions (P, 3)`` [m]: ``(vertices (V, 3) float32,
        normals (V, 3) float32)``."""
        V = self.vertex_count
        verts = np.zeros((V, 3), np.float32)
        normals = np.zeros((V, 3), np.float32)
        if V == 0:
            return verts, normals
        from softbody_server.geometry.embedding import embed

        pos = np.ascontiguousarray(positions, dtype=np.float64)
        for part in self.parts:
            sl = slice(part.particle_start, part.particle_start + part.particle_count)
            vs = slice(part.vertex_start, part.vertex_start + part.vertex_count)
            embed(part.embedding, pos[sl], verts[vs], normals[vs])
        return verts, normals

    def vertex_visible(self, cell_alive: np.ndarray) -> np.ndarray:
        """``(V,) bool``: a vertex is shown while its cell is alive."""
        vis = np.ones(self.vertex_count, bool)
        for part in self.parts:
            vc = np.asarray(part.embedding.vertex_cell, np.int64) + part.cell_start
            vs = slice(part.vertex_start, part.vertex_start + part.vertex_count)
            vis[vs] = cell_alive[vc]
        return vis

    def visible_faces(self, cell_alive: np.ndarray) -> np.ndarray:
        """``(F', 3) int32`` faces whose three vertices still have a live cell."""
        if not self.parts:
            return np.zeros((0, 3), np.int32)
        f = self.faces
        vis = self.vertex_visible(cell_alive)
        return f[vis[f].all(axis=1)].astype(np.int32)
