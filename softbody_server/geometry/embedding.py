"""Binding the mesh to the lattice and rebuilding it from deformed particles (method.md §5).

Every vertex is attached to the kept cell that contains it, or else to the nearest kept cell
(then its local coordinates lie outside [0, 1] and the map extrapolates). Its local coordinates
``t (3,)`` are measured from the cell's corner 0 in cell edges; both modes store the same ``t``
(at rest the corner frame's projections equal the trilinear coordinates) and the rest normal.

``trilinear`` (default)
    ``x = sum_c w_c(t) x_c`` over the 8 corners: smooth across cells. The normal is mapped by
    the cofactor of the map's Jacobian ``J = dx/dt`` (``cof J = det(J) J^-T``, the exact rule for
    normals under the local linearisation), then normalised.
``corner`` (the thesis's VertexCubeConnection)
    A frame at corner 0 with axes along the three edges leaving it (to corners 1, 2, 4):
    ``x = x_0 + sum_i t_i a_i``. The thesis rebuilt the normal as ``sum_i n_i a_i``, which tilts
    normals under shear and non-uniform stretch; the product uses the cofactor of the frame
    ``[a_0 a_1 a_2]`` instead (identical for rotations and uniform scaling, exact for any
    affine deformation).

Both modes reproduce the input exactly at rest and any affine deformation of the particles
exactly (trilinear weights sum to one and reproduce linear functions).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from softbody_server.errors import UserError
from softbody_server.geometry.lattice import Lattice
from softbody_server.geometry.mat3 import cofactor_columns

MODES = ("trilinear", "corner")


@dataclass
class Embedding:
    """How every mesh vertex follows the lattice (struct of arrays)."""

    mode: str
    vertex_cell: np.ndarray  # (V,) int32 cell index the vertex is bound to
    coords: np.ndarray  # (V, 3) float64 local coordinates from corner 0, in cell edges
    normals: np.ndarray  # (V, 3) float64 rest unit normals
    cells: np.ndarray  # (C, 8) int32 the lattice's cells (corner particle indices)

    @property
    def vertex_count(self) -> int:
        return len(self.vertex_cell)


@numba.njit(cache=True, nogil=True)
def _locate(vertices, origin, cell_size, cell_index, out_u, out_cell):
    """Cell for each vertex, and its position ``out_u`` in cell units of the index volume.

    ``origin``: position of the index volume's corner. The containing kept cell, else the kept
    cell among the 27 around it closest to the vertex (point-to-box distance), else -1 (the
    caller searches further).
    """
    nx, ny, nz = cell_index.shape
    for v in range(vertices.shape[0]):
        x = (vertices[v, 0] - origin[0]) / cell_size
        y = (vertices[v, 1] - origin[1]) / cell_size
        z = (vertices[v, 2] - origin[2]) / cell_size
        out_u[v, 0] = x
        out_u[v, 1] = y
        out_u[v, 2] = z
        i = min(max(int(np.floor(x)), 0), nx - 1)
        j = min(max(int(np.floor(y)), 0), ny - 1)
        k = min(max(int(np.floor(z)), 0), nz - 1)
        c = cell_index[i, j, k]
        if c < 0:
            best = np.inf
            for ii in range(max(i - 1, 0), min(i + 2, nx)):
                dx = max(ii - x, 0.0, x - ii - 1.0)
                for jj in range(max(j - 1, 0), min(j + 2, ny)):
                    dy = max(jj - y, 0.0, y - jj - 1.0)
                    for kk in range(max(k - 1, 0), min(k + 2, nz)):
                        cc = cell_index[ii, jj, kk]
                        if cc < 0:
                            continue
                        dz = max(kk - z, 0.0, z - kk - 1.0)
                        d = dx * dx + dy * dy + dz * dz
                        if d < best:
                            best = d
                            c = cc
        out_cell[v] = c


def attach(
    vertices: np.ndarray,
    normals: np.ndarray,
    lattice: Lattice,
    mode: str = "trilinear",
) -> Embedding:
    """Bind ``vertices (V, 3)`` and unit ``normals (V, 3)`` (normalised frame) to ``lattice``."""
    if mode not in MODES:
        raise UserError(f"embedding '{mode}' is unknown (choose {' or '.join(MODES)})")
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    normals = np.ascontiguousarray(normals, dtype=np.float64)
    if vertices.shape != normals.shape or vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError("vertices and normals must both be (V, 3)")
    if lattice.cell_count == 0:
        raise UserError("the lattice has no cells to attach the mesh to")
    cell_grid = lattice.cell_grid.astype(np.int64)
    lo = cell_grid.min(axis=0)
    local = cell_grid - lo
    cell_index = np.full(tuple(local.max(axis=0) + 1), -1, dtype=np.int32)
    cell_index[tuple(local.T)] = np.arange(len(local), dtype=np.int32)
    volume_origin = lattice.origin + lo * lattice.cell_size
    u = np.empty_like(vertices)  # vertex positions in cell units of the index volume
    vertex_cell = np.empty(len(vertices), dtype=np.int32)
    _locate(vertices, volume_origin, lattice.cell_size, cell_index, u, vertex_cell)
    far = vertex_cell < 0
    if far.any():  # rare: farther than one cell from every kept cell
        from scipy.spatial import cKDTree

        _, nearest = cKDTree(local + 0.5).query(u[far])
        vertex_cell[far] = nearest
    u -= local[vertex_cell]  # now local coordinates from each cell's corner 0
    return Embedding(
        mode=mode,
        vertex_cell=vertex_cell,
        coords=u,
        normals=normals.copy(),
        cells=lattice.cells,
    )


@numba.njit(cache=True, nogil=True)
def _embed_trilinear(cells, vertex_cell, coords, normals, pos, out_v, out_n):
    for v in range(vertex_cell.shape[0]):
        cell = vertex_cell[v]
        t0, t1, t2 = coords[v, 0], coords[v, 1], coords[v, 2]
        s0, s1, s2 = 1.0 - t0, 1.0 - t1, 1.0 - t2
        x0 = x1 = x2 = 0.0
        # Jacobian columns j_a = dx/dt_a
        ja0 = ja1 = ja2 = 0.0
        jb0 = jb1 = jb2 = 0.0
        jc0 = jc1 = jc2 = 0.0
        for c in range(8):
            p = cells[cell, c]
            px, py, pz = pos[p, 0], pos[p, 1], pos[p, 2]
            fx = t0 if c & 1 else s0
            fy = t1 if c & 2 else s1
            fz = t2 if c & 4 else s2
            gx = 1.0 if c & 1 else -1.0
            gy = 1.0 if c & 2 else -1.0
            gz = 1.0 if c & 4 else -1.0
            w = fx * fy * fz
            x0 += w * px
            x1 += w * py
            x2 += w * pz
            wa = gx * fy * fz
            wb = fx * gy * fz
            wc = fx * fy * gz
            ja0 += wa * px
            ja1 += wa * py
            ja2 += wa * pz
            jb0 += wb * px
            jb1 += wb * py
            jb2 += wb * pz
            jc0 += wc * px
            jc1 += wc * py
            jc2 += wc * pz
        out_v[v, 0] = x0
        out_v[v, 1] = x1
        out_v[v, 2] = x2
        _cofactor_normal(ja0, ja1, ja2, jb0, jb1, jb2, jc0, jc1, jc2, normals, v, out_n)


@numba.njit(cache=True, nogil=True)
def _embed_corner(cells, vertex_cell, coords, normals, pos, out_v, out_n):
    for v in range(vertex_cell.shape[0]):
        cell = vertex_cell[v]
        p0 = cells[cell, 0]
        p1 = cells[cell, 1]
        p2 = cells[cell, 2]
        p4 = cells[cell, 4]
        o0, o1, o2 = pos[p0, 0], pos[p0, 1], pos[p0, 2]
        a0, a1, a2 = pos[p1, 0] - o0, pos[p1, 1] - o1, pos[p1, 2] - o2
        b0, b1, b2 = pos[p2, 0] - o0, pos[p2, 1] - o1, pos[p2, 2] - o2
        c0, c1, c2 = pos[p4, 0] - o0, pos[p4, 1] - o1, pos[p4, 2] - o2
        t0, t1, t2 = coords[v, 0], coords[v, 1], coords[v, 2]
        out_v[v, 0] = o0 + t0 * a0 + t1 * b0 + t2 * c0
        out_v[v, 1] = o1 + t0 * a1 + t1 * b1 + t2 * c1
        out_v[v, 2] = o2 + t0 * a2 + t1 * b2 + t2 * c2
        _cofactor_normal(a0, a1, a2, b0, b1, b2, c0, c1, c2, normals, v, out_n)


@numba.njit(cache=True, nogil=True, inline="always")
def _cofactor_normal(a0, a1, a2, b0, b1, b2, c0, c1, c2, normals, v, out_n):
    """out_n[v] = normalise(cof([a b c]) n): n0 (b x c) + n1 (c x a) + n2 (a x b)."""
    n0, n1, n2 = normals[v, 0], normals[v, 1], normals[v, 2]
    bc0, bc1, bc2, ca0, ca1, ca2, ab0, ab1, ab2 = cofactor_columns(a0, a1, a2, b0, b1, b2,
                                                                  c0, c1, c2)  # fmt: skip
    m0 = n0 * bc0 + n1 * ca0 + n2 * ab0
    m1 = n0 * bc1 + n1 * ca1 + n2 * ab1
    m2 = n0 * bc2 + n1 * ca2 + n2 * ab2
    length = np.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    if length > 1e-300:
        out_n[v, 0] = m0 / length
        out_n[v, 1] = m1 / length
        out_n[v, 2] = m2 / length
    else:  # a collapsed cell: keep the rest normal
        out_n[v, 0] = n0
        out_n[v, 1] = n1
        out_n[v, 2] = n2


def embed(
    embedding: Embedding,
    particle_pos: np.ndarray,
    out_vertices: np.ndarray,
    out_normals: np.ndarray,
) -> None:
    """Rebuild the mesh from deformed ``particle_pos (P, 3) float64`` [m].

    Writes ``out_vertices (V, 3)`` and ``out_normals (V, 3)`` (float32 or float64, C-contiguous)
    in place; allocation-free and GIL-free in the compiled kernel.
    """
    kernel = _embed_trilinear if embedding.mode == "trilinear" else _embed_corner
    kernel(
        embedding.cells,
        embedding.vertex_cell,
        embedding.coords,
        embedding.normals,
        particle_pos,
        out_vertices,
        out_normals,
    )
