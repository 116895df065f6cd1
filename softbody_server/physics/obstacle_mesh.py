"""A static mesh obstacle's signed distance grid, made once at load
(:mod:`softbody_server.physics.obstacles`): exact point-triangle distances in a narrow band around
the surface, the sign from the voxeliser's inside test."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

MESH_BAND = 2  # cells on each side of a mesh surface with exact distances (3: 2.7x the build)


@njit(inline="always")
def _offset(px, py, pz, q, ex, ey, ez, fx, fy, fz):
    """``o = p - q`` and its dot products with ``e`` and ``f``: ``(ox, oy, oz, o.e, o.f)``."""
    ox, oy, oz = px - q[0], py - q[1], pz - q[2]
    return ox, oy, oz, ex * ox + ey * oy + ez * oz, fx * ox + fy * oy + fz * oz


@njit(inline="always")
def _sq_minus(ox, oy, oz, t, ex, ey, ez):
    """``|o - t e|^2``."""
    qx, qy, qz = ox - t * ex, oy - t * ey, oz - t * ez
    return qx * qx + qy * qy + qz * qz


@njit(inline="always")
def _point_triangle(px, py, pz, a, b, c):
    """Squared distance from a point to a triangle (Ericson, Real-Time Collision Detection)."""
    abx, aby, abz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    acx, acy, acz = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    apx, apy, apz, d1, d2 = _offset(px, py, pz, a, abx, aby, abz, acx, acy, acz)
    if d1 <= 0 and d2 <= 0:
        return apx * apx + apy * apy + apz * apz
    bpx, bpy, bpz, d3, d4 = _offset(px, py, pz, b, abx, aby, abz, acx, acy, acz)
    if d3 >= 0 and d4 <= d3:
        return bpx * bpx + bpy * bpy + bpz * bpz
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        return _sq_minus(apx, apy, apz, d1 / (d1 - d3), abx, aby, abz)
    cpx, cpy, cpz, d5, d6 = _offset(px, py, pz, c, abx, aby, abz, acx, acy, acz)
    if d6 >= 0 and d5 <= d6:
        return cpx * cpx + cpy * cpy + cpz * cpz
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        return _sq_minus(apx, apy, apz, d2 / (d2 - d6), acx, acy, acz)
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return _sq_minus(bpx, bpy, bpz, w, c[0] - b[0], c[1] - b[1], c[2] - b[2])
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    qx = apx - abx * v - acx * w
    qy = apy - aby * v - acy * w
    qz = apz - abz * v - acz * w
    return qx * qx + qy * qy + qz * qz


@njit(cache=True, nogil=True)
def _band_distances(verts, faces, origin, hg, band, D2):
    """``D2`` (nodes) = min squared distance to the triangles whose box (grown by ``band``
    cells) holds the node; untouched nodes keep their initial value."""
    nx, ny, nz = D2.shape
    for f in range(faces.shape[0]):
        a = verts[faces[f, 0]]
        b = verts[faces[f, 1]]
        c = verts[faces[f, 2]]
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        dims = (nx, ny, nz)
        for ax in range(3):
            m0 = min(a[ax], min(b[ax], c[ax]))
            m1 = max(a[ax], max(b[ax], c[ax]))
            lo[ax] = max(int(math.floor((m0 - origin[ax]) / hg)) - band, 0)
            hi[ax] = min(int(math.ceil((m1 - origin[ax]) / hg)) + band, dims[ax] - 1)
        for i in range(lo[0], hi[0] + 1):
            px = origin[0] + i * hg
            for j in range(lo[1], hi[1] + 1):
                py = origin[1] + j * hg
                for k in range(lo[2], hi[2] + 1):
                    pz = origin[2] + k * hg
                    d2 = _point_triangle(px, py, pz, a, b, c)
                    if d2 < D2[i, j, k]:
                        D2[i, j, k] = d2


@njit(cache=True, nogil=True)
def nearest_triangle_distance(verts, faces, P, out):
    """``out (N,)``: exact distance of each point ``P (N, 3)`` to the nearest triangle (every
    triangle tested: the reference for the grid, and the cost of the exact query without an
    acceleration structure)."""
    for i in range(P.shape[0]):
        best = np.inf
        for f in range(faces.shape[0]):
            d2 = _point_triangle(P[i, 0], P[i, 1], P[i, 2], verts[faces[f, 0]], verts[faces[f, 1]],
                                 verts[faces[f, 2]])  # fmt: skip
            best = min(best, d2)
        out[i] = math.sqrt(best)


def mesh_distance_grid(vertices, faces, spacing: float):
    """Signed distance grid of a closed mesh: ``(origin (3,), spacing, values (nx, ny, nz))``.

    Nodes within ``MESH_BAND`` cells of the surface hold the exact distance to the nearest
    triangle; farther nodes are clamped to the band (``±MESH_BAND spacing``), which particles
    never reach under the substep bound. The sign: a node is inside when the voxeliser's
    ``raycast`` inside test (winding number, 3-ray majority) puts the cell of edge ``spacing``
    centred on it inside.
    """
    from softbody_server.geometry.voxelize import voxelize

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int32)
    # the voxeliser's grid has cell centres at origin + (i + 1/2) spacing: our nodes
    vox = voxelize(v, f, spacing, method="raycast")
    origin = vox.origin + 0.5 * spacing
    inside = vox.state == 3  # voxelize.INSIDE
    band = MESH_BAND * spacing
    D2 = np.full(vox.shape, band * band)
    _band_distances(v, f, origin, float(spacing), MESH_BAND, D2)
    values = np.sqrt(D2)
    values[inside] *= -1.0
    return origin, float(spacing), values
