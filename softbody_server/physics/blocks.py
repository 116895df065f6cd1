"""Full rectangular blocks of particles, built without a mesh (benchmarks, tests, scenes)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softbody_server.physics.model import springs_from_grid


@dataclass
class BlockLattice:
    """The fields of ``geometry.lattice.Lattice`` that the physics reads."""

    particle_pos: np.ndarray  # (P, 3) float64 [m]
    particle_grid: np.ndarray  # (P, 3) int32
    cells: np.ndarray  # (C, 8) int32
    springs: np.ndarray  # (S, 2) int32
    rest_length: np.ndarray  # (S,) [m]
    stiffness_scale: np.ndarray  # (S,)
    neighbours: int
    cell_size: float
    origin: np.ndarray


def block_lattice(
    shape: int | tuple[int, int, int],
    *,
    spacing: float = 0.1,
    neighbours: int = 26,
    origin=(0.0, 0.0, 0.0),
) -> BlockLattice:
    """A full block of ``nx * ny * nz`` particles (lexicographic order, x slowest).

    ``shape``: particles per axis (an int means a cube); ``spacing`` [m]; ``origin`` [m].
    """
    nx, ny, nz = (shape, shape, shape) if np.isscalar(shape) else tuple(int(s) for s in shape)
    g = np.stack(
        np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), axis=-1
    ).reshape(-1, 3)
    grid = g.astype(np.int32)
    pos = np.asarray(origin, float) + grid * float(spacing)
    springs, rest = springs_from_grid(grid, pos, neighbours)
    # cells: corner c = dx + 2 dy + 4 dz, from the cell's lowest corner
    lin = lambda a, b, c: (a * ny + b) * nz + c  # noqa: E731
    cx, cy, cz = np.meshgrid(
        np.arange(max(nx - 1, 0)),
        np.arange(max(ny - 1, 0)),
        np.arange(max(nz - 1, 0)),
        indexing="ij",
    )
    cx, cy, cz = cx.ravel(), cy.ravel(), cz.ravel()
    cells = np.stack(
        [lin(cx + (c & 1), cy + ((c >> 1) & 1), cz + ((c >> 2) & 1)) for c in range(8)], axis=1
    ).astype(np.int32)
    return BlockLattice(
        particle_pos=pos,
        particle_grid=grid,
        cells=cells,
        springs=springs,
        rest_length=rest,
        stiffness_scale=np.ones(len(springs)),
        neighbours=neighbours,
        cell_size=float(spacing),
        origin=np.asarray(origin, float),
    )
