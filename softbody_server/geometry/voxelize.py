"""Which cells of a cubic grid lie inside a mesh (method.md §4, step 3).

Two methods, both compiled (numba, ``cache=True, nogil=True``); neither loops over cells ×
triangles.

``raster`` (default, the thesis's method)
    Every triangle is rasterised into Border cells with a 3D Bresenham walk that steps one cell
    at a time: walk the triangle's shortest edge A→B, and from points along A→B (at most 0.45 of
    a cell apart, A and B included) walk to C. The walk is the gap-free (supercover) variant: a
    step changes exactly one index, so consecutive cells share a face and every cell a segment
    passes through is marked. With the fan points closer than half a cell, no 6-connected chain
    of unmarked cells can cross the triangle (a cell that the triangle's plane cuts between two
    fan lines is cut only in a sliver narrower than half a cell, which never reaches the cell's
    centre or face centres). A stack flood fill then marks as Outside every unmarked cell that
    is 6-connected to the grid's boundary (the grid is padded by one empty cell on every side,
    so the fill goes all the way round); what stays unmarked is Inside. Border + Inside are kept.

    Open meshes: a hole smaller than about one cell is closed by the Border cells around its rim
    (the rim's cells touch each other), so the body stays solid. Through a hole larger than a
    cell the flood fill reaches the inside: the interior is then Outside and only the Border
    shell (one to two cells thick) is kept, i.e. the body becomes a hollow skin. The result is
    deterministic (no random directions, no dependence on triangle order).

``raycast``
    From every cell centre, rays along ``rays`` (odd, 3 or 5) axis directions (+x, +y, +z, then
    −x, −y) count their crossings with the surface, signed by the triangle's orientation
    (front/back). A centre is inside for one ray when the signed count (the winding number) is
    non-zero; the majority of the rays decides. All cell centres on one grid line share a ray
    line, so each triangle is intersected once with each grid line under it (a 2D scan of its
    projection) and the counts for the whole line come from one prefix sum. The point-in-
    triangle test is watertight: edge functions are exactly antisymmetric and points on an edge
    belong to exactly one of the two triangles sharing it (a top-left rule on the edge's
    direction), so a ray through a mesh edge or vertex counts once. Cells are Inside or
    Outside (no Border label).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from softbody_server.errors import UserError

NOT_SPECIFIED = 0
BORDER = 1
OUTSIDE = 2
INSIDE = 3

METHODS = ("raster", "raycast")
MAX_CELLS = 4_000_000  # padded grid cells; more takes too long to simulate anyway
# Distance between fan points along the base edge, in cells: must stay below 1/2 (see above).
FAN_SPACING = 0.45


@dataclass
class VoxelGrid:
    """Cell states of a padded grid: cell ``(i, j, k)`` spans ``origin + cell_size * [i, i+1)``."""

    origin: np.ndarray  # (3,) float64, corner of cell (0, 0, 0), normalised frame [m]
    cell_size: float  # cell edge [m]
    shape: tuple[int, int, int]
    state: np.ndarray  # (nx, ny, nz) int8: BORDER, OUTSIDE or INSIDE
    method: str = "raster"

    @property
    def kept(self) -> np.ndarray:
        """(nx, ny, nz) bool: Border or Inside cells, the ones the lattice is built from."""
        return (self.state == BORDER) | (self.state == INSIDE)

    def cell_centres(self) -> np.ndarray:
        """(nx, ny, nz, 3) float64 centres of all cells."""
        axes = [
            self.origin[a] + (np.arange(n) + 0.5) * self.cell_size for a, n in enumerate(self.shape)
        ]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def grid_for(
    lo: np.ndarray, hi: np.ndarray, cell_size: float
) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Origin and shape of the padded grid of cubic cells ``cell_size`` covering ``[lo, hi]``.

    The unpadded grid is centred on the bounding box (ceil(extent / cell_size) cells per axis);
    one empty cell is added on every side. Raises :class:`UserError` for a cell size that is not
    a positive finite number or a grid of more than :data:`MAX_CELLS` cells.
    """
    if not np.isfinite(cell_size) or cell_size <= 0:
        raise UserError(f"grid size {cell_size!r} must be a positive number")
    ratio = (hi - lo) / cell_size
    if not np.all(ratio < 1e6):
        raise UserError(f"grid size {cell_size:g} is absurdly fine (cell count over {MAX_CELLS})")
    counts = np.maximum(1, np.ceil(ratio - 1e-9)).astype(np.int64)
    total = int(np.prod(counts + 2))
    if total > MAX_CELLS:
        finest = float(np.cbrt(np.prod(hi - lo) / MAX_CELLS))
        raise UserError(
            f"grid size {cell_size:g} is too fine: {total} cells exceed the limit of "
            f"{MAX_CELLS} (use a grid size of at least about {finest:.3g})"
        )
    origin = (lo + hi) / 2.0 - counts * cell_size / 2.0 - cell_size
    shape = tuple(int(n) + 2 for n in counts)
    return origin.astype(np.float64), shape


def voxelize(
    vertices: np.ndarray,
    faces: np.ndarray,
    cell_size: float,
    *,
    method: str = "raster",
    rays: int = 3,
) -> VoxelGrid:
    """Classify the cells of a grid of edge ``cell_size`` against a triangle mesh.

    ``vertices (V, 3) float64`` and ``faces (F, 3) int`` are validated here (finite, indices in
    range) so the compiled kernels never see bad input. Returns a :class:`VoxelGrid` whose every
    cell is BORDER, OUTSIDE or INSIDE.
    """
    if method not in METHODS:
        raise UserError(f"voxelizer '{method}' is unknown (choose {' or '.join(METHODS)})")
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise UserError("mesh has no vertices")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise UserError("mesh has no triangle faces")
    finite, lo, hi = _bounds(vertices)
    if not finite:
        raise UserError("vertex coordinates contain NaN or Inf")
    if not _indices_valid(faces, len(vertices)):
        raise UserError("face indices out of range")
    origin, shape = grid_for(lo, hi, float(cell_size))
    grid_coords = (vertices - origin) / cell_size  # vertex positions in cell units
    state = np.zeros(shape, dtype=np.int8)
    if method == "raster":
        _raster_border(grid_coords, faces, state)
        _flood_fill(state)
    else:
        if rays % 2 == 0 or not 3 <= rays <= 5:
            raise UserError(f"rays={rays}: use an odd number of rays, 3 or 5")
        _raycast(grid_coords, faces, state, rays)
    return VoxelGrid(
        origin=origin, cell_size=float(cell_size), shape=shape, state=state, method=method
    )


@numba.njit(cache=True, nogil=True)
def _bounds(vertices):
    """(all finite, min corner, max corner) in one pass."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for v in range(vertices.shape[0]):
        for a in range(3):
            x = vertices[v, a]
            if not np.isfinite(x):
                return False, lo, hi
            lo[a] = min(lo[a], x)
            hi[a] = max(hi[a], x)
    return True, lo, hi


@numba.njit(cache=True, nogil=True)
def _indices_valid(faces, vertex_count):
    for f in range(faces.shape[0]):
        for c in range(3):
            if faces[f, c] < 0 or faces[f, c] >= vertex_count:
                return False
    return True


# --- raster: Bresenham border + flood fill -------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _cell_of(x: float, n: int) -> int:
    """Index of the cell containing coordinate ``x`` (cell units), clamped to the unpadded range."""
    i = int(np.floor(x))
    if i < 1:
        return 1
    if i > n - 2:
        return n - 2
    return i


@numba.njit(cache=True, nogil=True, inline="always")
def _axis_setup(p, q, n):
    """Start cell, step, steps left, first boundary parameter and its increment for one axis."""
    c0 = _cell_of(p, n)
    c1 = _cell_of(q, n)
    d = q - p
    step = 1 if c1 > c0 else (-1 if c1 < c0 else 0)
    left = abs(c1 - c0)
    if step != 0 and d != 0.0:
        boundary = c0 + 1.0 if step > 0 else float(c0)
        return c0, step, left, (boundary - p) / d, 1.0 / abs(d)
    return c0, step, left, np.inf, 0.0


@numba.njit(cache=True, nogil=True)
def _walk(state, p0, p1, p2, q0, q1, q2):
    """Mark every cell the segment p→q (cell units) passes through: supercover 3D Bresenham.

    Each step changes one index by one (Amanatides–Woo order: the axis whose next cell boundary
    the segment reaches first), exactly |Δi|+|Δj|+|Δk| steps, so it always ends in q's cell.
    """
    nx, ny, nz = state.shape
    i, si, li, ti, di = _axis_setup(p0, q0, nx)
    j, sj, lj, tj, dj = _axis_setup(p1, q1, ny)
    k, sk, lk, tk, dk = _axis_setup(p2, q2, nz)
    state[i, j, k] = BORDER
    for _ in range(li + lj + lk):
        if li > 0 and (lj == 0 or ti <= tj) and (lk == 0 or ti <= tk):
            i += si
            ti += di
            li -= 1
        elif lj > 0 and (lk == 0 or tj <= tk):
            j += sj
            tj += dj
            lj -= 1
        else:
            k += sk
            tk += dk
            lk -= 1
        state[i, j, k] = BORDER


@numba.njit(cache=True, nogil=True)
def _raster_border(u, faces, state):
    """Mark the Border cells of every triangle (``u``: vertex positions in cell units)."""
    nx, ny, nz = state.shape
    for f in range(faces.shape[0]):
        ia, ib, ic = faces[f, 0], faces[f, 1], faces[f, 2]
        # fast path: the whole triangle inside one cell (most faces of a detailed mesh)
        ca = (_cell_of(u[ia, 0], nx), _cell_of(u[ia, 1], ny), _cell_of(u[ia, 2], nz))
        cb = (_cell_of(u[ib, 0], nx), _cell_of(u[ib, 1], ny), _cell_of(u[ib, 2], nz))
        cc = (_cell_of(u[ic, 0], nx), _cell_of(u[ic, 1], ny), _cell_of(u[ic, 2], nz))
        if ca == cb and cb == cc:
            state[ca[0], ca[1], ca[2]] = BORDER
            continue
        # the base A→B is the shortest edge: fewest fan lines
        lab = (u[ia, 0] - u[ib, 0]) ** 2 + (u[ia, 1] - u[ib, 1]) ** 2 + (u[ia, 2] - u[ib, 2]) ** 2
        lbc = (u[ib, 0] - u[ic, 0]) ** 2 + (u[ib, 1] - u[ic, 1]) ** 2 + (u[ib, 2] - u[ic, 2]) ** 2
        lca = (u[ic, 0] - u[ia, 0]) ** 2 + (u[ic, 1] - u[ia, 1]) ** 2 + (u[ic, 2] - u[ia, 2]) ** 2
        if lbc <= lab and lbc <= lca:
            ia, ib, ic = ib, ic, ia
            base = lbc
        elif lca <= lab and lca <= lbc:
            ia, ib, ic = ic, ia, ib
            base = lca
        else:
            base = lab
        a0, a1, a2 = u[ia, 0], u[ia, 1], u[ia, 2]
        b0, b1, b2 = u[ib, 0], u[ib, 1], u[ib, 2]
        c0, c1, c2 = u[ic, 0], u[ic, 1], u[ic, 2]
        _walk(state, a0, a1, a2, b0, b1, b2)
        m = max(1, int(np.ceil(np.sqrt(base) / FAN_SPACING)))
        for k in range(m + 1):
            s = k / m
            _walk(state, a0 + s * (b0 - a0), a1 + s * (b1 - a1), a2 + s * (b2 - a2), c0, c1, c2)


@numba.njit(cache=True, nogil=True)
def _flood_fill(state):
    """Unmarked cells 6-connected to the grid boundary become OUTSIDE, the rest INSIDE."""
    nx, ny, nz = state.shape
    stack = np.empty(nx * ny * nz, np.int64)
    top = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if i == 0 or j == 0 or k == 0 or i == nx - 1 or j == ny - 1 or k == nz - 1:
                    if state[i, j, k] == NOT_SPECIFIED:
                        state[i, j, k] = OUTSIDE
                        stack[top] = (i * ny + j) * nz + k
                        top += 1
    while top > 0:
        top -= 1
        flat = stack[top]
        k = flat % nz
        j = (flat // nz) % ny
        i = flat // (ny * nz)
        for a in range(6):
            ii, jj, kk = i, j, k
            if a == 0:
                ii -= 1
            elif a == 1:
                ii += 1
            elif a == 2:
                jj -= 1
            elif a == 3:
                jj += 1
            elif a == 4:
                kk -= 1
            else:
                kk += 1
            if ii < 0 or jj < 0 or kk < 0 or ii >= nx or jj >= ny or kk >= nz:
                continue
            if state[ii, jj, kk] == NOT_SPECIFIED:
                state[ii, jj, kk] = OUTSIDE
                stack[top] = (ii * ny + jj) * nz + kk
                top += 1
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if state[i, j, k] == NOT_SPECIFIED:
                    state[i, j, k] = INSIDE


# --- raycast: signed crossing counts along grid lines ----------------------------------------


@numba.njit(cache=True, nogil=True, inline="always")
def _edge(px, py, qx, qy, x, y):
    """Twice the signed area of (p, q, point); exactly antisymmetric in p and q."""
    return (px - x) * (qy - y) - (py - y) * (qx - x)


@numba.njit(cache=True, nogil=True, inline="always")
def _owns(px, py, qx, qy):
    """Whether the directed edge p→q owns the points exactly on it (top-left rule)."""
    dy = qy - py
    return dy > 0.0 or (dy == 0.0 and qx - px > 0.0)


@numba.njit(cache=True, nogil=True, inline="always")
def _passes(w, px, py, qx, qy):
    return w > 0.0 or (w == 0.0 and _owns(px, py, qx, qy))


@numba.njit(cache=True, nogil=True)
def _crossings(u, faces, a1, a2, ax, n1, n2, n3, acc):
    """Signed crossings of every triangle with the grid lines along axis ``ax``.

    Grid line (i, j) runs through the cell centres (i + 1/2, j + 1/2) in the (a1, a2) plane.
    A crossing at depth z between the centres m and m+1 adds the triangle's orientation sign
    (+1 where the surface's normal points along +ax) to ``acc[i, j, m + 1]``.
    """
    for f in range(faces.shape[0]):
        ia, ib, ic = faces[f, 0], faces[f, 1], faces[f, 2]
        ax_, ay_, az_ = u[ia, a1], u[ia, a2], u[ia, ax]
        bx_, by_, bz_ = u[ib, a1], u[ib, a2], u[ib, ax]
        cx_, cy_, cz_ = u[ic, a1], u[ic, a2], u[ic, ax]
        i_lo = max(0, int(np.ceil(min(ax_, bx_, cx_) - 0.5)))
        i_hi = min(n1 - 1, int(np.floor(max(ax_, bx_, cx_) - 0.5)))
        j_lo = max(0, int(np.ceil(min(ay_, by_, cy_) - 0.5)))
        j_hi = min(n2 - 1, int(np.floor(max(ay_, by_, cy_) - 0.5)))
        for i in range(i_lo, i_hi + 1):
            x = i + 0.5
            for j in range(j_lo, j_hi + 1):
                y = j + 0.5
                w0 = _edge(bx_, by_, cx_, cy_, x, y)  # weight of A
                w1 = _edge(cx_, cy_, ax_, ay_, x, y)  # weight of B
                w2 = _edge(ax_, ay_, bx_, by_, x, y)  # weight of C
                total = w0 + w1 + w2
                if total == 0.0:
                    continue  # the triangle is edge-on to this direction
                if (
                    _passes(w0, bx_, by_, cx_, cy_)
                    and _passes(w1, cx_, cy_, ax_, ay_)
                    and _passes(w2, ax_, ay_, bx_, by_)
                ):
                    sign = 1
                elif (
                    _passes(-w0, cx_, cy_, bx_, by_)
                    and _passes(-w1, ax_, ay_, cx_, cy_)
                    and _passes(-w2, bx_, by_, ax_, ay_)
                ):
                    sign = -1
                else:
                    continue
                z = (w0 * az_ + w1 * bz_ + w2 * cz_) / total
                m = int(np.floor(z - 0.5))
                if m < -1:
                    m = -1
                elif m > n3 - 1:
                    m = n3 - 1
                acc[i, j, m + 1] += sign


@numba.njit(cache=True, nogil=True)
def _vote(acc, votes, forward, backward):
    """Add one vote per ray direction (+ax and/or −ax) where the winding number is non-zero."""
    n1, n2, n3 = votes.shape
    for i in range(n1):
        for j in range(n2):
            if backward:  # ray towards −ax: crossings below the centre
                below = 0
                for k in range(n3):
                    below += acc[i, j, k]
                    if below != 0:
                        votes[i, j, k] += 1
            if forward:  # ray towards +ax: crossings above the centre
                above = 0
                for k in range(n3 - 1, -1, -1):
                    above += acc[i, j, k + 1]
                    if above != 0:
                        votes[i, j, k] += 1


@numba.njit(cache=True, nogil=True)
def _classify(votes, rays, state):
    n1, n2, n3 = state.shape
    for i in range(n1):
        for j in range(n2):
            for k in range(n3):
                state[i, j, k] = INSIDE if 2 * votes[i, j, k] > rays else OUTSIDE


def _raycast(u: np.ndarray, faces: np.ndarray, state: np.ndarray, rays: int) -> None:
    votes = np.zeros(state.shape, dtype=np.int16)
    for ax in range(3):
        forward = True  # +x, +y, +z always
        backward = ax < rays - 3  # then -x, -y for rays = 5
        a1, a2 = (ax + 1) % 3, (ax + 2) % 3
        n1, n2, n3 = state.shape[a1], state.shape[a2], state.shape[ax]
        acc = np.zeros((n1, n2, n3 + 1), dtype=np.int32)
        _crossings(u, faces, a1, a2, ax, n1, n2, n3, acc)
        _vote(acc, np.transpose(votes, (a1, a2, ax)), forward, backward)
    _classify(votes, rays, state)
