"""The static model: what does not change during a step (rest shape, springs, masses, tables).

A :class:`Model` is built from one or more lattices (``geometry.lattice.Lattice`` or anything
with the same fields) and owns the kernel-side neighbour table. Topology edits (cuts, a new
neighbourhood) go through :meth:`Model.set_springs` / :meth:`Model.remove_particles`, which
rebuild the table; the state is kept by the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from softbody_server.errors import UserError

# Lattice directions, in neighbourhood order: 6 axis, 12 face diagonals, 8 body diagonals.
_AXIS = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
_FACE = (
    [(a, b, 0) for a in (1, -1) for b in (1, -1)]
    + [(a, 0, b) for a in (1, -1) for b in (1, -1)]
    + [(0, a, b) for a in (1, -1) for b in (1, -1)]
)
_BODY = [(a, b, c) for a in (1, -1) for b in (1, -1) for c in (1, -1)]
DIRECTIONS = np.array(_AXIS + _FACE + _BODY, dtype=np.int32)
NEIGHBOURHOODS = (6, 18, 26)


def directions(neighbours: int) -> np.ndarray:
    """The first ``neighbours`` lattice directions ``(K, 3) int32`` (K = 6, 18 or 26)."""
    if neighbours not in NEIGHBOURHOODS:
        raise UserError(f"neighbours must be 6, 18 or 26 (got {neighbours!r})")
    return DIRECTIONS[:neighbours]


def _direction_code(d: np.ndarray) -> np.ndarray:
    return (d[..., 0] + 1) * 9 + (d[..., 1] + 1) * 3 + (d[..., 2] + 1)


_SLOT_OF_CODE = np.full(27, -1, dtype=np.int32)
_SLOT_OF_CODE[_direction_code(DIRECTIONS)] = np.arange(26, dtype=np.int32)


def springs_from_grid(
    particle_grid: np.ndarray,
    rest_positions: np.ndarray,
    neighbours: int,
    alive: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Springs ``(S, 2) int32`` (i < j) and rest lengths ``(S,)`` [m] between lattice neighbours.

    ``particle_grid (P, 3) int32`` integer lattice coordinates; ``rest_positions (P, 3)`` [m];
    particles with ``alive == False`` get no spring. (Same rule as
    ``geometry.lattice.build_springs``; kept here so the physics can rebuild springs on its own.)
    """
    grid = np.asarray(particle_grid, dtype=np.int64)
    P = grid.shape[0]
    if P == 0:
        return np.zeros((0, 2), np.int32), np.zeros(0)
    lo = grid.min(axis=0) - 1
    g = grid - lo
    dims = g.max(axis=0) + 2
    keys = (g[:, 0] * dims[1] + g[:, 1]) * dims[2] + g[:, 2]
    order = np.argsort(keys)
    sorted_keys = keys[order]
    ok = np.ones(P, bool) if alive is None else np.asarray(alive, bool)
    pairs = []
    for d in directions(neighbours):
        if tuple(d) <= (0, 0, 0):  # each unordered pair once: only "positive" directions
            continue
        nk = keys + (d[0] * dims[1] + d[1]) * dims[2] + d[2]
        pos = np.searchsorted(sorted_keys, nk)
        pos = np.minimum(pos, P - 1)
        hit = (sorted_keys[pos] == nk) & ok
        j = order[pos[hit]]
        i = np.nonzero(hit)[0]
        keep = ok[j]
        pairs.append(np.stack([i[keep], j[keep]], axis=1))
    springs = np.concatenate(pairs).astype(np.int32) if pairs else np.zeros((0, 2), np.int32)
    springs.sort(axis=1)
    springs = springs[np.lexsort((springs[:, 1], springs[:, 0]))]
    rp = np.asarray(rest_positions, dtype=np.float64)
    rest = np.linalg.norm(rp[springs[:, 1]] - rp[springs[:, 0]], axis=1)
    return springs, rest


@dataclass
class BodyPart:
    """Where one body lives inside the concatenated model."""

    name: str
    particle_start: int
    particle_count: int
    cell_start: int
    cell_count: int
    vertex_start: int = 0
    vertex_count: int = 0
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int32))  # global ids
    embedding: Any = None  # geometry.embedding.Embedding (body-local indices) or None
    rest_vertices: np.ndarray | None = None  # (V, 3) float64, world frame
    source: Any = None  # the geometry Body, when built from a mesh


@dataclass
class Model:
    """Static arrays of the simulation (SI units; particle index = stable id).

    Attributes:
        rest_positions: ``(P, 3) float64`` [m], rest shape in the world frame.
        particle_grid: ``(P, 3) int32`` integer lattice coordinates (per body).
        springs: ``(S, 2) int32`` live springs, particle index pairs ``i < j``.
        rest_length: ``(S,) float64`` [m].
        stiffness_scale: ``(S,) float64`` multiplier of the global stiffness ``k``.
        cells: ``(C, 8) int32`` corner particles (corner ``dx + 2 dy + 4 dz``).
        cell_alive: ``(C,) bool``; a cell dies with any of its corners.
        alive: ``(P,) bool``; removed particles stay in the arrays, frozen.
        pinned: ``(P,) bool`` anchored particles.
        neighbours: 6, 18 or 26.
        slot_directions: ``(K, 3) int32`` lattice direction of each neighbour-table slot.
        slot_neighbour: ``(K, P) int32`` the kernel's neighbour table (self = no spring).
        slot_offset: ``(K,) int64`` dominant ``j - p`` per slot; block_mode ``(nblocks, K) uint8``
            1 where a block's springs all follow it; slot_bits ``(P,) uint32`` bit k = has slot k.
        run_ptr, runs: the other (block, slot) pairs as runs of one offset each
            (``physics.layout.build_runs``): ``(nblocks * K + 1,) int32`` and ``(R, 5) int32``.
        slot_spring: ``(K, P) int32`` spring index of each slot (-1 = none).
        slot_rest: ``(K,)`` [m] rest length of each slot (uniform path), state dtype.
        slot_rest_table, slot_stiffness_table: ``(K, P)`` (non-uniform path) or ``(1, 1)`` dummies.
        uniform: True when every spring of a slot has the slot's rest length and scale 1.
        dtype: numpy dtype of the kernel arrays (float32 or float64).
    """

    rest_positions: np.ndarray
    particle_grid: np.ndarray
    springs: np.ndarray
    rest_length: np.ndarray
    stiffness_scale: np.ndarray
    cells: np.ndarray
    cell_alive: np.ndarray
    alive: np.ndarray
    pinned: np.ndarray
    neighbours: int
    parts: list[BodyPart]
    dtype: np.dtype
    slot_directions: np.ndarray = None
    slot_neighbour: np.ndarray = None
    slot_spring: np.ndarray = None
    slot_rest: np.ndarray = None
    slot_rest_table: np.ndarray = None
    slot_stiffness_table: np.ndarray = None
    uniform: bool = True
    frozen: np.ndarray = None  # (P,) uint8 = pinned | dead
    cell_size: float = 0.0  # [m] lattice spacing of the first body
    slot_offset: np.ndarray = None
    block_mode: np.ndarray = None
    slot_bits: np.ndarray = None
    run_ptr: np.ndarray = None
    runs: np.ndarray = None

    @property
    def particle_count(self) -> int:
        return int(self.rest_positions.shape[0])

    @property
    def spring_count(self) -> int:
        return int(self.springs.shape[0])

    @property
    def cell_count(self) -> int:
        return int(self.cells.shape[0])

    @classmethod
    def from_lattices(
        cls,
        lattices: list[Any],
        *,
        offsets: list[np.ndarray] | None = None,
        names: list[str] | None = None,
        neighbours: int | None = None,
        dtype: str | np.dtype = "float32",
    ) -> Model:
        """Concatenate lattices (each with ``particle_pos, particle_grid, cells, springs,
        rest_length, stiffness_scale, neighbours``) into one model; ``offsets`` [m] translate."""
        pos, grid, springs, rest, scale, cells, parts = [], [], [], [], [], [], []
        p0 = c0 = 0
        for b, lat in enumerate(lattices):
            off = np.zeros(3) if offsets is None else np.asarray(offsets[b], float)
            pp = np.asarray(lat.particle_pos, np.float64) + off
            P = pp.shape[0]
            pos.append(pp)
            grid.append(np.asarray(lat.particle_grid, np.int32))
            springs.append(np.asarray(lat.springs, np.int32) + p0)
            rest.append(np.asarray(lat.rest_length, np.float64))
            sc = getattr(lat, "stiffness_scale", None)
            scale.append(np.ones(len(lat.springs)) if sc is None else np.asarray(sc, np.float64))
            cl = np.asarray(lat.cells, np.int32).reshape(-1, 8)
            cells.append(cl + p0)
            parts.append(
                BodyPart(
                    name=(names[b] if names else f"body{b}"),
                    particle_start=p0,
                    particle_count=P,
                    cell_start=c0,
                    cell_count=cl.shape[0],
                )
            )
            p0 += P
            c0 += cl.shape[0]
        if neighbours is None:
            neighbours = max(int(lat.neighbours) for lat in lattices)
        P = p0
        model = cls(
            rest_positions=np.concatenate(pos) if pos else np.zeros((0, 3)),
            particle_grid=np.concatenate(grid) if grid else np.zeros((0, 3), np.int32),
            springs=np.concatenate(springs) if springs else np.zeros((0, 2), np.int32),
            rest_length=np.concatenate(rest) if rest else np.zeros(0),
            stiffness_scale=np.concatenate(scale) if scale else np.zeros(0),
            cells=np.concatenate(cells) if cells else np.zeros((0, 8), np.int32),
            cell_alive=np.ones(c0, bool),
            alive=np.ones(P, bool),
            pinned=np.zeros(P, bool),
            neighbours=int(neighbours),
            parts=parts,
            dtype=np.dtype(dtype),
        )
        model.rebuild_tables()
        return model

    # -- topology -------------------------------------------------------------------------

    def rebuild_tables(self) -> None:
        """Rebuild the kernel's neighbour table and slot tables from ``springs``."""
        P = self.particle_count
        K = 26 if self.neighbours == 26 else self.neighbours
        dirs = directions(self.neighbours)
        slot_of_code = np.full(27, -1, np.int32)
        slot_of_code[_direction_code(dirs)] = np.arange(K, dtype=np.int32)
        nbr = np.tile(np.arange(P, dtype=np.int32), (K, 1))
        spr = np.full((K, P), -1, np.int32)
        rest_tab = np.zeros((K, P), np.float64)
        scale_tab = np.ones((K, P), np.float64)
        S = self.spring_count
        if S:
            i, j = self.springs[:, 0], self.springs[:, 1]
            d = self.particle_grid[j].astype(np.int64) - self.particle_grid[i]
            if np.abs(d).max() > 1:
                raise UserError("springs must join lattice neighbours (grid offsets in {-1,0,1})")
            slot_ij = slot_of_code[_direction_code(d)]
            slot_ji = slot_of_code[_direction_code(-d)]
            if (slot_ij < 0).any():
                raise UserError(
                    f"a spring's direction is outside the {self.neighbours}-neighbourhood"
                )
            ids = np.arange(S, dtype=np.int32)
            nbr[slot_ij, i] = j
            nbr[slot_ji, j] = i
            spr[slot_ij, i] = ids
            spr[slot_ji, j] = ids
            rest_tab[slot_ij, i] = self.rest_length
            rest_tab[slot_ji, j] = self.rest_length
            scale_tab[slot_ij, i] = self.stiffness_scale
            scale_tab[slot_ji, j] = self.stiffness_scale
        # uniform path: every spring in slot k has the same rest length and scale 1
        slot_rest = np.zeros(K, np.float64)
        uniform = True
        for kk in range(K):
            has = spr[kk] >= 0
            if not has.any():
                continue
            r = rest_tab[kk, has]
            slot_rest[kk] = r.mean()
            if np.ptp(r) > 1e-9 * max(r.mean(), 1e-12) or np.any(scale_tab[kk, has] != 1.0):
                uniform = False
        self._contiguity(nbr)
        self.slot_directions = dirs
        self.slot_neighbour = nbr
        self.slot_spring = spr
        self.slot_rest = slot_rest.astype(self.dtype)
        self.uniform = uniform
        if uniform:
            self.slot_rest_table = np.zeros((1, 1), self.dtype)
            self.slot_stiffness_table = np.zeros((1, 1), self.dtype)
        else:
            self.slot_rest_table = rest_tab.astype(self.dtype)
            self.slot_stiffness_table = scale_tab.astype(self.dtype)
        self.refresh_frozen()

    def _contiguity(self, nbr: np.ndarray) -> None:
        """Per slot the dominant index offset ``j - p``, per (block, slot) whether every spring
        of the block follows it (contiguous SIMD loads), and per particle its slot bits."""
        from softbody_server.physics.kernels import BLOCK
        from softbody_server.physics.layout import build_runs

        K, P = nbr.shape
        ids = np.arange(P, dtype=np.int64)
        has = nbr != ids
        off = np.zeros(K, np.int64)
        for kk in range(K):
            d = nbr[kk][has[kk]] - ids[has[kk]]
            if d.size:
                vals, counts = np.unique(d, return_counts=True)
                off[kk] = vals[np.argmax(counts)]
        nblk = (P + BLOCK - 1) // BLOCK
        pad = nblk * BLOCK - P
        follows = ~has | (nbr == ids + off[:, None])
        target = ids[None, :] + off[:, None]
        inside = (target >= 0) & (target < P)
        ok = np.pad(follows & inside, ((0, 0), (0, pad)), constant_values=True)
        mode = ok.reshape(K, nblk, BLOCK).all(axis=2).T.astype(np.uint8)  # (nblk, K)
        mode[:, off == 0] = 0
        bits = np.zeros(P, np.uint32)
        for kk in range(K):
            bits |= has[kk].astype(np.uint32) << np.uint32(kk)
        self.slot_offset = off
        self.block_mode = np.ascontiguousarray(mode)
        self.slot_bits = bits
        self.run_ptr, self.runs = build_runs(nbr, self.block_mode, BLOCK)

    @property
    def topology(self) -> tuple:
        """The explicit kernels' topology arguments: ``(run_ptr, runs, slot_offset, block_mode,
        slot_bits, slot_rest, slot_rest_table, slot_stiffness_table)``."""
        return (
            self.run_ptr,
            self.runs,
            self.slot_offset,
            self.block_mode,
            self.slot_bits,
            self.slot_rest,
            self.slot_rest_table,
            self.slot_stiffness_table,
        )

    @property
    def contiguous_fraction(self) -> float:
        """Share of (block, slot) pairs on the contiguous-load path."""
        return float(self.block_mode.mean()) if self.block_mode.size else 0.0

    def refresh_frozen(self) -> None:
        self.frozen = (self.pinned | ~self.alive).astype(np.uint8)

    def set_springs(
        self, springs: np.ndarray, rest_length: np.ndarray, stiffness_scale=None, *, neighbours=None
    ) -> None:
        """Replace the springs (and optionally the neighbourhood), then rebuild the tables."""
        self.springs = np.asarray(springs, np.int32).reshape(-1, 2)
        self.rest_length = np.asarray(rest_length, np.float64)
        self.stiffness_scale = (
            np.ones(len(self.springs))
            if stiffness_scale is None
            else np.asarray(stiffness_scale, np.float64)
        )
        if neighbours is not None:
            self.neighbours = int(neighbours)
        self.rebuild_tables()

    def remove_particles(self, indices: np.ndarray) -> int:
        """Mark particles dead, drop their springs and cells; returns how many were removed."""
        idx = np.unique(np.asarray(indices, np.int64).ravel())
        if idx.size and (idx.min() < 0 or idx.max() >= self.particle_count):
            raise UserError(f"cut: particle index out of range 0..{self.particle_count - 1}")
        idx = idx[self.alive[idx]]
        if idx.size == 0:
            return 0
        self.alive[idx] = False
        keep = self.alive[self.springs[:, 0]] & self.alive[self.springs[:, 1]]
        self.springs = self.springs[keep]
        self.rest_length = self.rest_length[keep]
        self.stiffness_scale = self.stiffness_scale[keep]
        if self.cell_count:
            self.cell_alive &= self.alive[self.cells].all(axis=1)
        self.rebuild_tables()
        return int(idx.size)

    def set_dtype(self, dtype) -> None:
        self.dtype = np.dtype(dtype)
        self.rebuild_tables()
