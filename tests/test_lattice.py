"""Lattice: exact spring counts, neighbourhood degrees, ordering and the carving rules."""

from __future__ import annotations

import numpy as np
import pytest

from softbody_server.errors import UserError
from softbody_server.geometry.lattice import (
    CORNER_OFFSETS,
    block_lattice,
    build_lattice,
    build_springs,
    row_order,
    sorted_springs,
)


def expected_springs(n: int, neighbours: int) -> int:
    count = 3 * n * n * (n - 1)
    if neighbours >= 18:
        count += 6 * n * (n - 1) ** 2
    if neighbours == 26:
        count += 4 * (n - 1) ** 3
    return count


@pytest.mark.parametrize("neighbours", [6, 18, 26])
@pytest.mark.parametrize("n", [2, 3, 4, 7])
def test_block_spring_counts_are_exact(n, neighbours):
    lattice = block_lattice(n, spacing=0.1, neighbours=neighbours)
    assert lattice.particle_count == n**3
    assert lattice.cell_count == (n - 1) ** 3
    assert lattice.spring_count == expected_springs(n, neighbours)
    assert len(np.unique(np.sort(lattice.springs, axis=1), axis=0)) == lattice.spring_count
    assert (lattice.springs[:, 0] != lattice.springs[:, 1]).all()


@pytest.mark.parametrize("neighbours", [6, 18, 26])
def test_an_interior_particle_has_exactly_its_neighbourhood(neighbours):
    lattice = block_lattice(5, spacing=1.0, neighbours=neighbours)
    centre = int(np.flatnonzero((lattice.particle_grid == 2).all(axis=1))[0])
    degree = np.bincount(lattice.springs.reshape(-1), minlength=lattice.particle_count)
    assert degree[centre] == neighbours
    ends = lattice.springs[(lattice.springs == centre).any(axis=1)]
    other = np.where(ends[:, 0] == centre, ends[:, 1], ends[:, 0])
    offsets = lattice.particle_grid[other] - lattice.particle_grid[centre]
    assert len(np.unique(offsets, axis=0)) == neighbours
    assert np.abs(offsets).max() == 1
    assert set(np.abs(offsets).sum(axis=1)) == {6: {1}, 18: {1, 2}, 26: {1, 2, 3}}[neighbours]


def test_rest_lengths_and_stiffness():
    h = 0.25
    lattice = block_lattice(3, spacing=h, neighbours=26)
    pos, springs = lattice.particle_pos, lattice.springs
    delta = pos[springs[:, 1]] - pos[springs[:, 0]]
    np.testing.assert_allclose(lattice.rest_length, np.linalg.norm(delta, axis=1), rtol=1e-15)
    lengths = np.unique(np.round(lattice.rest_length / h, 12))
    np.testing.assert_allclose(lengths, [1.0, np.sqrt(2), np.sqrt(3)])
    np.testing.assert_array_equal(lattice.stiffness_scale, 1.0)
    assert lattice.springs.dtype == np.int32 and lattice.springs.shape[1] == 2


@pytest.mark.parametrize("shape", [(6, 5, 7), (9, 3, 3), (3, 9, 3), (4, 4, 4)])
def test_particles_are_in_row_order_and_cells_reference_their_corners(shape):
    rng = np.random.default_rng(3)
    kept = rng.random(shape) < 0.4
    origin = np.array([0.1, -0.2, 0.3])
    h = 0.05
    lattice = build_lattice(kept, origin, h, neighbours=18)
    g = lattice.particle_grid.astype(np.int64)
    nodes = np.zeros(np.array(shape) + 1, bool)
    nodes[tuple(g.T)] = True
    a0, a1, a2 = row_order(nodes)
    keys = (g[:, a0] * 1000 + g[:, a1]) * 1000 + g[:, a2]
    assert (np.diff(keys) > 0).all()
    cg = lattice.cell_grid.astype(np.int64)
    assert (np.diff((cg[:, a0] * 1000 + cg[:, a1]) * 1000 + cg[:, a2]) > 0).all()
    np.testing.assert_array_equal(cg[np.lexsort(cg.T[::-1])], np.argwhere(kept))
    assert (lattice.springs[:, 0] < lattice.springs[:, 1]).all()
    for c, offset in enumerate(CORNER_OFFSETS):
        np.testing.assert_array_equal(g[lattice.cells[:, c]], lattice.cell_grid + offset)
    np.testing.assert_allclose(lattice.particle_pos, origin + g * h)
    np.testing.assert_allclose(lattice.cell_centres, origin + (lattice.cell_grid + 0.5) * h)
    # particles only at corners of kept cells, and every one of them is used
    assert len(np.unique(lattice.cells)) == lattice.particle_count


def test_rows_run_along_the_axis_of_the_longest_rows():
    # a slab long in x: rows along x (x fastest); a cube (a tie) keeps grid order, z fastest
    assert row_order(np.ones((20, 4, 6), bool)) == (1, 2, 0)
    assert row_order(np.ones((4, 20, 6), bool)) == (0, 2, 1)
    assert row_order(np.ones((5, 5, 5), bool)) == (0, 1, 2)
    g = build_lattice(np.ones((19, 3, 5), bool), np.zeros(3), 1.0).particle_grid
    np.testing.assert_array_equal(np.diff(g[:20, 0]), 1)  # the first row: x = 0 .. 19


def test_springs_only_among_kept_particles():
    kept = np.zeros((4, 4, 4), dtype=bool)
    kept[0, 0, 0] = kept[3, 3, 3] = True  # two cells, two empty cells apart
    lattice = build_lattice(kept, np.zeros(3), 1.0, neighbours=26)
    assert lattice.particle_count == 16
    assert lattice.spring_count == 2 * expected_springs(2, 26)
    # one empty cell apart, the nearest corners are body-diagonal lattice neighbours
    kept = np.zeros((3, 3, 3), dtype=bool)
    kept[0, 0, 0] = kept[2, 2, 2] = True
    lattice = build_lattice(kept, np.zeros(3), 1.0, neighbours=26)
    assert lattice.spring_count == 2 * expected_springs(2, 26) + 1


def test_build_springs_matches_and_drops_dead_particles():
    lattice = block_lattice(4, spacing=0.5, neighbours=26)
    # a block's springs come sorted by (i, j) (sorted_springs); build_springs in lattice order
    springs, rest = sorted_springs(*build_springs(lattice.particle_grid, lattice.particle_pos, 26))
    np.testing.assert_array_equal(springs, lattice.springs)
    np.testing.assert_array_equal(rest, lattice.rest_length)
    interior = int(np.flatnonzero((lattice.particle_grid == 1).all(axis=1))[0])
    alive = np.ones(lattice.particle_count, dtype=bool)
    alive[interior] = False
    springs, rest = build_springs(lattice.particle_grid, lattice.particle_pos, 26, alive=alive)
    assert len(springs) == lattice.spring_count - 26
    assert not (springs == interior).any()
    six, _ = build_springs(lattice.particle_grid, lattice.particle_pos, 6)
    assert len(six) == expected_springs(4, 6)


def test_bad_arguments():
    with pytest.raises(UserError, match="6, 18 or 26"):
        block_lattice(3, spacing=1.0, neighbours=12)
    with pytest.raises(UserError, match="n >= 2"):
        block_lattice(1, spacing=1.0)
    with pytest.raises(UserError, match="too small"):
        build_lattice(np.zeros((2, 2, 2), dtype=bool), np.zeros(3), 1.0)
