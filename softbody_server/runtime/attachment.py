"""The mesh's attachment to the lattice as viewers receive it, and embedding it with numpy.

The physics embeds the mesh with a compiled kernel (:mod:`softbody_server.geometry.embedding`).
A viewer that gets only particle positions (the native protocol's version 2, the browser's
skinned mesh) needs the attachment itself, once per topology: for every vertex the 8 corner
particles of its cell (global particle indices), its local coordinates in the cell and its rest
normal. From it:

- :func:`embed` rebuilds the deformed mesh (vertices and cofactor normals, both modes) with
  vectorised numpy, to float32 rounding of the kernel's result;
- :func:`tet_weights` gives each vertex 4 particles and 4 weights: the cell split into 6
  tetrahedra along its main diagonal (Kuhn), and the vertex's barycentric coordinates in the
  tetrahedron that holds it. That map is piecewise linear, exact for any affine deformation of a
  cell, and what a skinned mesh with one bone per particle (4 influences) reproduces.
"""

from __future__ import annotations

import dataclasses

import numpy as np

_BITS = np.array([1, 2, 4])


@dataclasses.dataclass(frozen=True)
class Attachment:
    """Per mesh vertex: ``corners (V, 8) int32`` global particle indices of its cell (corner
    ``c = dx + 2 dy + 4 dz``), ``coords (V, 3) float32`` local coordinates from corner 0 in cell
    edges, ``normals (V, 3) float32`` rest unit normals; ``mode`` "trilinear" or "corner"."""

    mode: str
    corners: np.ndarray
    coords: np.ndarray
    normals: np.ndarray

    @property
    def vertex_count(self) -> int:
        return len(self.corners)


def of_parts(parts, vertex_count: int) -> Attachment:
    """The attachment of a simulator's embedded parts
    (:func:`~softbody_server.runtime.frames.embedded_parts`); vertices no part covers (none
    today) get corner 0 and weight 0."""
    corners = np.zeros((vertex_count, 8), np.int32)
    coords = np.zeros((vertex_count, 3), np.float32)
    normals = np.zeros((vertex_count, 3), np.float32)
    mode = "trilinear"
    for embedding, p0, _p1, v0, v1 in parts:
        corners[v0:v1] = embedding.cells[embedding.vertex_cell] + p0
        coords[v0:v1] = embedding.coords
        normals[v0:v1] = embedding.normals
        mode = embedding.mode
    for a in (corners, coords, normals):
        a.flags.writeable = False
    return Attachment(mode=mode, corners=corners, coords=coords, normals=normals)


def weights(mode: str, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(W (V, 8), G (V, 8, 3))`` float64: ``x = sum_c W_c x_c`` and the Jacobian's columns
    ``dx/dt_a = sum_c G_ca x_c``; constant per topology."""
    t = np.asarray(coords, np.float64)
    n = len(t)
    c = np.arange(8)
    on = (c[None, :, None] >> np.arange(3)[None, None, :]) & 1  # (1, 8, 3) corner bits
    if mode == "trilinear":
        f = np.where(on, t[:, None, :], 1.0 - t[:, None, :])  # (V, 8, 3) per-axis factors
        g = np.where(on, 1.0, -1.0) * np.ones((n, 1, 1))
        w = f.prod(axis=2)
        grad = np.empty((n, 8, 3))
        grad[..., 0] = g[..., 0] * f[..., 1] * f[..., 2]
        grad[..., 1] = f[..., 0] * g[..., 1] * f[..., 2]
        grad[..., 2] = f[..., 0] * f[..., 1] * g[..., 2]
        return w, grad
    # corner frame: x = x0 + sum_a t_a (x_{2^a} - x0)
    w = np.zeros((n, 8))
    w[:, 0] = 1.0 - t.sum(axis=1)
    grad = np.zeros((n, 8, 3))
    for a in range(3):
        w[:, 1 << a] = t[:, a]
        grad[:, 0, a] = -1.0
        grad[:, 1 << a, a] = 1.0
    return w, grad


class Embedder:
    """Rebuilds the mesh from particle positions with numpy (:func:`embed`), with the weights
    computed once for an :class:`Attachment`."""

    def __init__(self, attachment: Attachment) -> None:
        self.corners = np.asarray(attachment.corners, np.intp)
        self.normals = np.asarray(attachment.normals, np.float64)
        w, grad = weights(attachment.mode, attachment.coords)
        # (V, 4, 8): the position's weights, then the Jacobian's 3 columns, one batched matmul
        self.weights = np.ascontiguousarray(
            np.concatenate([w[:, None, :], grad.transpose(0, 2, 1)], 1)
        )

    def __call__(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices (V, 3) float32, normals (V, 3) float32)`` for ``positions (P, 3)``."""
        x = np.asarray(positions, np.float64)[self.corners]  # (V, 8, 3)
        out = np.matmul(self.weights, x)  # (V, 4, 3): position, then dx/dt_a for a = 0, 1, 2
        vertices, a, b, c = out[:, 0], out[:, 1], out[:, 2], out[:, 3]
        n = self.normals
        m = n[:, :1] * np.cross(b, c) + n[:, 1:2] * np.cross(c, a) + n[:, 2:3] * np.cross(a, b)
        length = np.linalg.norm(m, axis=1, keepdims=True)
        ok = length > 1e-300
        normals = np.where(ok, m / np.where(ok, length, 1.0), n)  # collapsed cell: rest normal
        return vertices.astype(np.float32), normals.astype(np.float32)


def embed(attachment: Attachment, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The deformed mesh for ``positions (P, 3)`` (one-off; keep an :class:`Embedder` to embed
    many frames of one topology)."""
    return Embedder(attachment)(positions)


def tet_weights(attachment: Attachment) -> tuple[np.ndarray, np.ndarray]:
    """``(particles (V, 4) int32, weights (V, 4) float32)``: each vertex in the Kuhn
    tetrahedron of its cell that holds it (see the module docstring). The weights sum to 1 and
    reproduce the vertex at rest and under any affine deformation; outside ``[0, 1]^3`` (a
    vertex attached to the nearest cell) one may be negative."""
    t = np.asarray(attachment.coords, np.float64)
    corners = np.asarray(attachment.corners)
    if attachment.mode == "corner":  # already affine per cell, on corners 0, 1, 2 and 4
        w = np.concatenate([1.0 - t.sum(axis=1, keepdims=True), t], axis=1)
        return corners[:, [0, 1, 2, 4]].astype(np.int32), w.astype(np.float32)
    order = np.argsort(-t, axis=1, kind="stable")  # axes by decreasing coordinate
    s = np.take_along_axis(t, order, axis=1)
    w = np.stack([1.0 - s[:, 0], s[:, 0] - s[:, 1], s[:, 1] - s[:, 2], s[:, 2]], axis=1)
    bit = _BITS[order]
    corner = np.stack(
        [np.zeros(len(t), np.intp), bit[:, 0], bit[:, 0] + bit[:, 1], bit.sum(axis=1)], axis=1
    )
    particles = np.take_along_axis(corners, corner, axis=1)
    return particles.astype(np.int32), w.astype(np.float32)


def tet_embed(particles: np.ndarray, w: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """The vertices a skinned mesh shows: ``sum_k w_k x_{particles_k}`` ``(V, 3) float64``."""
    x = np.asarray(positions, np.float64)[particles]
    return np.einsum("vk,vkd->vd", np.asarray(w, np.float64), x)


def refined_weights(attachment: Attachment) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A finer 4-weight embedding: each cell split into 24 tetrahedra (its centre, a face's
    centre and an edge of that face), so the piecewise-linear map matches the trilinear one at
    the corners, the face centres and the cell centre (about 4 times closer than
    :func:`tet_weights` between them; exact for affine deformations).

    Returns ``(groups (Q, 8) int32, points (V, 4) int32, weights (V, 4) float32)``: point ``q``
    is the mean of the particles ``groups[q]`` (1, 4 or 8 of them, padded with -1; the trilinear
    map's value at a corner, a face centre or the cell centre, see :func:`point_positions`), and
    vertex ``v`` is ``sum_k weights[v, k] point[points[v, k]]``. The corner embedding mode is
    affine per cell already: its points are its 4 corner particles."""
    corners = np.asarray(attachment.corners)
    n = len(corners)
    if attachment.mode == "corner":
        particles, w = tet_weights(attachment)
        rows = np.full((n, 4, 8), -1, np.int64)
        rows[..., 0] = particles
    else:
        u = np.asarray(attachment.coords, np.float64) - 0.5
        au = np.abs(u)
        a = np.argmax(au, axis=1)
        other = np.array([[1, 2], [0, 2], [0, 1]])[a]  # the face's two axes
        oa = np.take_along_axis(au, other, axis=1)
        pick = np.argmax(oa, axis=1)
        b = np.take_along_axis(other, pick[:, None], axis=1)[:, 0]  # towards the edge
        c = np.take_along_axis(other, 1 - pick[:, None], axis=1)[:, 0]  # along the edge
        rows_n = np.arange(n)
        ua, ub, uc = u[rows_n, a], u[rows_n, b], u[rows_n, c]
        side_a = (ua >= 0).astype(np.int64) << a
        side_b = (ub >= 0).astype(np.int64) << b
        bit_c = np.int64(1) << c
        aub = np.abs(ub)
        w = np.stack([1.0 - 2.0 * np.abs(ua), 2.0 * (np.abs(ua) - aub), aub - uc, aub + uc], 1)
        bits = np.arange(8)
        on_face = ((bits[None, :] >> a[:, None]) & 1) == (ua[:, None] >= 0)  # (V, 8)
        face = np.where(on_face, corners, -1)
        rows = np.full((n, 4, 8), -1, np.int64)
        rows[:, 0] = corners  # the cell centre: all 8
        rows[:, 1] = face  # the face centre: its 4 corners
        rows[:, 2, 0] = corners[rows_n, side_a + side_b]
        rows[:, 3, 0] = corners[rows_n, side_a + side_b + bit_c]
    rows = np.sort(rows.reshape(-1, 8), axis=1)[:, ::-1]  # ids first, -1 padding last
    groups, inverse = np.unique(rows, axis=0, return_inverse=True)
    return (
        groups.astype(np.int32),
        inverse.reshape(n, 4).astype(np.int32),
        np.asarray(w, np.float32),
    )


def point_positions(groups: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """``(Q, 3) float64``: each point's position, the mean of its group's particles."""
    x = np.asarray(positions, np.float64)
    valid = groups >= 0
    total = np.einsum("qk,qkd->qd", valid.astype(np.float64), x[np.where(valid, groups, 0)])
    return total / valid.sum(axis=1, keepdims=True)
