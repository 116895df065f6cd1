"""The particle lattice carved to a mesh (method.md §3 and §4, step 4).

Particles sit at the corners of the kept cells only; each cell holds its 8 corner particle
indices; springs join kept particles that are lattice neighbours for a neighbourhood of 6 (axis),
18 (+ face diagonals) or 26 (+ body diagonals). Everything is a struct of arrays, built with a
dense index volume over the integer grid coordinates and constant offsets (no per-particle
objects, no Python loop over particles).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from softbody_server.errors import UserError
from softbody_server.params import NEIGHBOURHOODS, check_neighbours  # noqa: F401 (re-export)

# Lattice directions, in neighbourhood order: 6 axis, 12 face diagonals, 8 body diagonals (the
# first 6, 18 or 26 form a neighbourhood; the physics's neighbour-table slots follow this order).
_AXIS = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
_FACE = (
    [(a, b, 0) for a in (1, -1) for b in (1, -1)]
    + [(a, 0, b) for a in (1, -1) for b in (1, -1)]
    + [(0, a, b) for a in (1, -1) for b in (1, -1)]
)
_BODY = [(a, b, c) for a in (1, -1) for b in (1, -1) for c in (1, -1)]
DIRECTIONS = np.array(_AXIS + _FACE + _BODY, dtype=np.int32)


def directions(neighbours: int) -> np.ndarray:
    """The first ``neighbours`` lattice directions ``(K, 3) int32`` (K = 6, 18 or 26)."""
    return DIRECTIONS[: check_neighbours(neighbours)]


def _half(neighbours: int) -> np.ndarray:
    """The "positive" half of a neighbourhood (first non-zero component > 0): each spring once
    (from its lower-index particle when the particles are in x, y, z grid order)."""
    d = DIRECTIONS[:neighbours].astype(np.int64)
    first = np.where(d[:, 0] != 0, d[:, 0], np.where(d[:, 1] != 0, d[:, 1], d[:, 2]))
    return d[first > 0]


HALF_OFFSETS = {n: _half(n) for n in NEIGHBOURHOODS}
# corner c of a cell sits at cell_grid + CORNER_OFFSETS[c]; c = dx + 2*dy + 4*dz
CORNER_OFFSETS = np.array([(c & 1, (c >> 1) & 1, (c >> 2) & 1) for c in range(8)], dtype=np.int64)


@dataclass
class Lattice:
    """Particles, cells and springs of a soft body at rest (normalised frame, SI units)."""

    particle_pos: np.ndarray  # (P, 3) float64 rest positions [m]
    particle_grid: np.ndarray  # (P, 3) int32 integer lattice coordinates
    cells: np.ndarray  # (C, 8) int32 corner particle indices, corner c = dx + 2*dy + 4*dz
    cell_grid: np.ndarray  # (C, 3) int32 lattice coordinates of each cell's corner 0
    cell_centres: np.ndarray  # (C, 3) float64 [m]
    springs: np.ndarray  # (S, 2) int32 particle index pairs
    rest_length: np.ndarray  # (S,) float64 [m]
    stiffness_scale: np.ndarray  # (S,) float64 multiplier of the global stiffness k
    neighbours: int
    origin: np.ndarray  # (3,) float64 position of lattice coordinate (0, 0, 0) [m]
    cell_size: float  # [m]

    @property
    def particle_count(self) -> int:
        return len(self.particle_pos)

    @property
    def cell_count(self) -> int:
        return len(self.cells)

    @property
    def spring_count(self) -> int:
        return len(self.springs)


@numba.njit(cache=True, nogil=True)
def _springs_kernel(grid, index, offsets, pos, out, out_length):
    """Fill ``out`` with (p, q) for every particle p and half-offset o with q at p + o,
    and ``out_length`` with |pos[q] - pos[p]|.

    ``grid (P, 3)`` non-negative coordinates, ``index`` dense volume (-1 = no live particle).
    Returns the spring count; springs come sorted by p (cache locality).
    """
    nx, ny, nz = index.shape
    count = 0
    for p in range(grid.shape[0]):
        gx, gy, gz = grid[p, 0], grid[p, 1], grid[p, 2]
        if index[gx, gy, gz] != p:
            continue  # not alive
        for o in range(offsets.shape[0]):
            x = gx + offsets[o, 0]
            y = gy + offsets[o, 1]
            z = gz + offsets[o, 2]
            if x < 0 or y < 0 or z < 0 or x >= nx or y >= ny or z >= nz:
                continue
            q = index[x, y, z]
            if q >= 0:
                out[count, 0] = p
                out[count, 1] = q
                dx = pos[q, 0] - pos[p, 0]
                dy = pos[q, 1] - pos[p, 1]
                dz = pos[q, 2] - pos[p, 2]
                out_length[count] = np.sqrt(dx * dx + dy * dy + dz * dz)
                count += 1
    return count


def build_springs(
    particle_grid: np.ndarray,
    particle_pos: np.ndarray,
    neighbours: int,
    alive: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Springs between lattice-neighbour particles and their rest lengths.

    ``particle_grid (P, 3) int`` lattice coordinates, ``particle_pos (P, 3) float64`` *rest*
    positions [m], ``alive (P,) bool`` (default: all). Returns ``springs (S, 2) int32`` and
    ``rest_length (S,) float64`` [m]. Used at build time, for a live neighbourhood change and
    after cuts (particle indices stay as given).
    """
    neighbours = check_neighbours(neighbours)
    grid = np.asarray(particle_grid, dtype=np.int64)
    count = len(grid)
    if count == 0:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float64)
    grid = grid - grid.min(axis=0)
    index = np.full(tuple(grid.max(axis=0) + 1), -1, dtype=np.int32)
    ids = np.arange(count, dtype=np.int32)
    if alive is not None:
        alive = np.asarray(alive, dtype=bool)
        index[tuple(grid[alive].T)] = ids[alive]
    else:
        index[tuple(grid.T)] = ids
    return _springs(grid, index, np.asarray(particle_pos, dtype=np.float64), neighbours)


def _springs(grid, index, pos, neighbours) -> tuple[np.ndarray, np.ndarray]:
    offsets = HALF_OFFSETS[neighbours]
    out = np.empty((len(grid) * len(offsets), 2), dtype=np.int32)
    out_length = np.empty(len(out), dtype=np.float64)
    used = _springs_kernel(grid, index, offsets, pos, out, out_length)
    return out[:used].copy(), out_length[:used].copy()


def row_order(nodes: np.ndarray) -> tuple[int, int, int]:
    """The axes of a lattice's particle order, slowest first: the last (fastest) is the one
    along which the particles form the longest rows (fewest maximal runs of consecutive
    particles), so that the explicit spring loops (``physics.layout``: one constant-offset
    run per row and slot group, widened to 16 lanes) have the fewest runs and masked lanes;
    the other two keep their order. Ties keep z fastest (a full block: x, y, z)."""
    nodes = np.asarray(nodes, bool)
    rows = []
    for a in range(3):
        prev = np.zeros_like(nodes)
        sl = [slice(None)] * 3
        sl[a] = slice(1, None)
        src = [slice(None)] * 3
        src[a] = slice(None, -1)
        prev[tuple(sl)] = nodes[tuple(src)]
        rows.append(int((nodes & ~prev).sum()))
    fast = min((2, 1, 0), key=lambda a: rows[a])  # fewest rows; z, then y, on a tie
    return (*(a for a in range(3) if a != fast), fast)


def build_lattice(
    kept: np.ndarray, origin: np.ndarray, cell_size: float, neighbours: int = 26
) -> Lattice:
    """Particles at the corners of the ``kept (nx, ny, nz) bool`` cells, and their springs.

    Cell ``(i, j, k)`` spans ``origin + cell_size * [i, i+1) x ...``; particle lattice
    coordinate ``g`` sits at ``origin + cell_size * g``. Particles and cells are in grid order
    along the axes of :func:`row_order` (lexicographic, slowest axis first, the fastest the one
    with the longest rows: x, y, z for a box), springs sorted by ``(i, j)`` with ``i < j``.
    """
    neighbours = check_neighbours(neighbours)
    kept = np.asarray(kept, dtype=bool)
    if kept.ndim != 3:
        raise ValueError("kept must be a 3D boolean volume")
    if not kept.any():
        raise UserError("no cell is kept: the mesh is too small to fill one cell")
    origin = np.asarray(origin, dtype=np.float64)
    # a node is a particle when any of the (up to) 8 cells around it is kept
    nodes = np.zeros(tuple(np.array(kept.shape) + 1), dtype=bool)
    for dx, dy, dz in CORNER_OFFSETS:
        nodes[dx : dx + kept.shape[0], dy : dy + kept.shape[1], dz : dz + kept.shape[2]] |= kept
    axes = row_order(nodes)
    particle_grid = np.argwhere(nodes.transpose(axes))[:, np.argsort(axes)]
    cell_grid = np.argwhere(kept.transpose(axes))[:, np.argsort(axes)].astype(np.int64)
    index = np.full(nodes.shape, -1, dtype=np.int32)
    index[tuple(particle_grid.T)] = np.arange(len(particle_grid), dtype=np.int32)
    corners = cell_grid[:, None, :] + CORNER_OFFSETS[None, :, :]  # (C, 8, 3)
    cells = index[corners[..., 0], corners[..., 1], corners[..., 2]]
    particle_pos = origin + particle_grid * float(cell_size)
    springs = _springs(particle_grid, index, particle_pos, neighbours)
    if axes != (0, 1, 2):
        springs = sorted_springs(*springs)  # i < j, as in grid order
    return _lattice(particle_grid, particle_pos, cells, cell_grid, springs, neighbours, origin,
                    cell_size)  # fmt: skip


def _lattice(grid, pos, cells, cell_grid, springs, neighbours, origin, cell_size) -> Lattice:
    """The :class:`Lattice` of these arrays (``springs``: ``(pairs, rest lengths)``)."""
    pairs, rest_length = springs
    return Lattice(
        particle_pos=pos,
        particle_grid=grid.astype(np.int32),
        cells=np.ascontiguousarray(cells, dtype=np.int32),
        cell_grid=cell_grid.astype(np.int32),
        cell_centres=origin + (cell_grid + 0.5) * float(cell_size),
        springs=pairs,
        rest_length=rest_length,
        stiffness_scale=np.ones(len(pairs), dtype=np.float64),
        neighbours=neighbours,
        origin=origin.copy(),
        cell_size=float(cell_size),
    )


def sorted_springs(springs: np.ndarray, rest_length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Springs ``(i, j)`` with ``i < j``, sorted by ``i`` then ``j`` (and their rest lengths)."""
    springs = np.sort(np.asarray(springs, np.int32).reshape(-1, 2), axis=1)
    order = np.lexsort((springs[:, 1], springs[:, 0]))
    return springs[order], np.asarray(rest_length, np.float64)[order]


def block_lattice(
    shape: int | tuple[int, int, int],
    *,
    spacing: float = 1.0,
    neighbours: int = 26,
    origin=(0.0, 0.0, 0.0),
) -> Lattice:
    """A full block of ``nx * ny * nz`` particles (lexicographic order, x slowest) and its
    ``(nx-1)(ny-1)(nz-1)`` cells; ``spacing`` [m], ``origin`` [m] of particle (0, 0, 0).

    An int ``n`` means an ``n^3`` cube (``n >= 2``); a shape may be one particle thick (e.g.
    ``(2, 1, 1)``: one spring, no cell). Springs are sorted by ``(i, j)`` (:func:`sorted_springs`).
    """
    neighbours = check_neighbours(neighbours)
    if np.isscalar(shape):
        if int(shape) < 2:
            raise UserError(f"block of n={shape} particles per side: need n >= 2")
        shape = (int(shape),) * 3
    nx, ny, nz = (int(s) for s in shape)
    if min(nx, ny, nz) < 1:
        raise UserError(f"block {shape}: need at least one particle per axis")
    if not np.isfinite(spacing) or spacing <= 0:
        raise UserError(f"spacing {spacing!r} must be a positive number")
    origin = np.asarray(origin, dtype=np.float64)
    grid = np.stack(
        np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), axis=-1
    ).reshape(-1, 3)
    particle_grid = grid.astype(np.int32)
    particle_pos = origin + particle_grid * float(spacing)
    springs = sorted_springs(*build_springs(particle_grid, particle_pos, neighbours))
    cell_grid = np.argwhere(np.ones((max(nx - 1, 0), max(ny - 1, 0), max(nz - 1, 0)), bool))
    corners = cell_grid[:, None, :] + CORNER_OFFSETS[None, :, :]  # (C, 8, 3)
    cells = (corners[..., 0] * ny + corners[..., 1]) * nz + corners[..., 2]
    return _lattice(particle_grid, particle_pos, cells, cell_grid, springs, neighbours, origin,
                    spacing)  # fmt: skip
