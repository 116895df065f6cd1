"""The model: what does not change during a step (rest shape, springs, pins, floor, tables).

A :class:`Model` is made by :class:`~softbody_server.physics.builder.ModelBuilder` (``finalize``)
and owns the kernel-side neighbour table. It is not changed after that: a topology edit (a cut,
a new neighbourhood) returns a *new* model (:meth:`Model.with_springs`,
:meth:`Model.without_particles`) with rebuilt tables, so ``reset`` goes back to the finalized
object itself and a snapshot taken by a viewer never changes under it. The state is kept by
the simulator.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from softbody_server.errors import UserError
from softbody_server.geometry.lattice import DIRECTIONS, directions, sorted_springs
from softbody_server.geometry.lattice import build_springs as _lattice_springs
from softbody_server.params import NEIGHBOURHOODS  # noqa: F401 (re-export)


def _direction_code(d: np.ndarray) -> np.ndarray:
    return (d[..., 0] + 1) * 9 + (d[..., 1] + 1) * 3 + (d[..., 2] + 1)


_SLOT_OF_CODE = np.full(27, -1, dtype=np.int32)
_SLOT_OF_CODE[_direction_code(DIRECTIONS)] = np.arange(26, dtype=np.int32)


class Floor(NamedTuple):
    """A ground plane ``y = height`` [m] with Coulomb ``friction`` and normal ``restitution``."""

    height: float = 0.0
    friction: float = 0.5
    restitution: float = 0.0


@dataclass
class BodyPart:
    """Where one body lives inside the concatenated model (its mesh, if any, is a part of
    :class:`softbody_server.skin.Skin`)."""

    name: str
    particle_start: int
    particle_count: int
    cell_start: int
    cell_count: int


@njit(cache=True, nogil=True)
def _drop_springs(nbr_old, spr_old, keep, newid, nbr, spr):
    """``nbr, spr (K, P)``: the neighbour and spring tables without the springs ``keep`` drops
    (their slots: self, -1), the kept springs renumbered by ``newid``."""
    K, P = spr_old.shape
    for kk in range(K):
        for p in range(P):
            s = spr_old[kk, p]
            if s >= 0 and keep[s]:
                nbr[kk, p] = nbr_old[kk, p]
                spr[kk, p] = newid[s]
            else:
                nbr[kk, p] = p
                spr[kk, p] = -1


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
        floor: :class:`Floor` or None (no ground contact).
        slot_directions: ``(K, 3) int32`` lattice direction of each neighbour-table slot.
        slot_neighbour: ``(K, P) int32`` the kernel's neighbour table (self = no spring).
        slot_offset: ``(K,) int64`` dominant ``j - p`` per slot; slot_bits ``(P,) uint32`` bit k =
            has slot k.
        slot_groups: ``(G, 3) int32`` the slots that share one spring loop
            (``physics.layout.slot_groups``; -1 = no member).
        run_ptr, runs: each (block, group) pair as runs of one offset per member
            (``physics.layout.build_group_runs``): ``(nblocks * G + 1,) int32``, ``(R, 7) int32``.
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
    floor: Floor | None = None
    collisions: Any = None  # collision_scene.Collisions ([effects.collisions]) or None
    obstacles: Any = None  # physics.obstacles.ObstacleSet ([[obstacles]]) or None
    slot_offset: np.ndarray = None
    slot_bits: np.ndarray = None
    run_ptr: np.ndarray = None
    runs: np.ndarray = None
    slot_groups: np.ndarray = None

    @property
    def particle_count(self) -> int:
        return int(self.rest_positions.shape[0])

    @property
    def spring_count(self) -> int:
        return int(self.springs.shape[0])

    @property
    def cell_count(self) -> int:
        return int(self.cells.shape[0])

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
        present = spr >= 0
        slots = ((rest_tab[kk, has], scale_tab[kk, has]) for kk, has in enumerate(present))
        if not self._set_slots(dirs, nbr, spr, slots):
            self.slot_rest_table = rest_tab.astype(self.dtype)
            self.slot_stiffness_table = scale_tab.astype(self.dtype)
        self.refresh_frozen()

    def _set_slots(self, dirs, nbr: np.ndarray, spr: np.ndarray, slots) -> bool:
        """Store the slot tables (``dirs`` directions, ``nbr`` neighbours, ``spr`` springs) and
        each slot's mean rest length; ``slots`` gives, per slot, the rest lengths and stiffness
        scales of its springs. The uniform path holds when every spring in a slot has the same
        rest length and scale 1: then the per-particle tables are 1x1 placeholders; otherwise
        the caller fills them. Returns whether the body is uniform."""
        slot_rest = np.zeros(len(nbr), np.float64)
        uniform = True
        for kk, (r, scale) in enumerate(slots):
            if not len(r):
                continue
            slot_rest[kk] = r.mean()
            if np.ptp(r) > 1e-9 * max(r.mean(), 1e-12) or np.any(scale != 1.0):
                uniform = False
        self._contiguity(dirs, nbr)
        self.slot_directions = dirs
        self.slot_neighbour = nbr
        self.slot_spring = spr
        self.slot_rest = slot_rest.astype(self.dtype)
        self.uniform = uniform
        if uniform:
            self.slot_rest_table = np.zeros((1, 1), self.dtype)
            self.slot_stiffness_table = np.zeros((1, 1), self.dtype)
        return uniform

    def _contiguity(self, dirs: np.ndarray, nbr: np.ndarray) -> None:
        """Per slot the dominant index offset ``j - p``, per particle its slot bits, and the
        slot groups' constant-offset runs (``physics.layout``)."""
        from softbody_server.physics.kernels.springs import BLOCK
        from softbody_server.physics.layout import build_group_runs, slot_groups

        K, P = nbr.shape
        ids = np.arange(P, dtype=np.int64)
        has = nbr != ids
        off = np.zeros(K, np.int64)
        for kk in range(K):
            d = nbr[kk][has[kk]] - ids[has[kk]]
            if d.size:
                vals, counts = np.unique(d, return_counts=True)
                off[kk] = vals[np.argmax(counts)]
        bits = np.zeros(P, np.uint32)
        for kk in range(K):
            bits |= has[kk].astype(np.uint32) << np.uint32(kk)
        self.slot_offset = off
        self.slot_bits = bits
        self.slot_groups = slot_groups(dirs, off)
        self.run_ptr, self.runs = build_group_runs(nbr, self.slot_groups, BLOCK)

    @property
    def topology(self) -> tuple:
        """The explicit kernels' topology arguments: ``(run_ptr, runs, slot_groups, slot_bits,
        slot_rest, slot_rest_table, slot_stiffness_table)``."""
        return (
            self.run_ptr,
            self.runs,
            self.slot_groups,
            self.slot_bits,
            self.slot_rest,
            self.slot_rest_table,
            self.slot_stiffness_table,
        )

    def refresh_frozen(self) -> None:
        self.frozen = (self.pinned | ~self.alive).astype(np.uint8)

    def with_springs(self, springs, rest_length, stiffness_scale=None, *, neighbours=None):
        """A new model with these springs (and optionally neighbourhood); this one unchanged."""
        new = dataclasses.replace(
            self,
            springs=np.asarray(springs, np.int32).reshape(-1, 2),
            rest_length=np.asarray(rest_length, np.float64),
            stiffness_scale=(
                np.ones(len(springs))
                if stiffness_scale is None
                else np.asarray(stiffness_scale, np.float64)
            ),
            neighbours=self.neighbours if neighbours is None else int(neighbours),
            alive=self.alive.copy(),
            cell_alive=self.cell_alive.copy(),
        )
        new.rebuild_tables()
        return new

    def with_neighbours(self, neighbours: int) -> Model:
        """A new model whose springs join each body's live lattice neighbours for
        ``neighbours`` (6, 18 or 26; springs from ``geometry.lattice``, sorted by ``(i, j)``)."""
        springs, rest = [], []
        for part in self.parts:
            sl = slice(part.particle_start, part.particle_start + part.particle_count)
            s, r = sorted_springs(
                *_lattice_springs(
                    self.particle_grid[sl], self.rest_positions[sl], neighbours, self.alive[sl]
                )
            )
            springs.append(s + part.particle_start)
            rest.append(r)
        return self.with_springs(np.concatenate(springs), np.concatenate(rest),
                                 neighbours=neighbours)  # fmt: skip

    def without_particles(self, indices) -> tuple[Model, int]:
        """A new model without these particles (dead, frozen; their springs and cells gone)
        and how many were removed; ``(self, 0)`` when none was alive."""
        idx = np.unique(np.asarray(indices, np.int64).ravel())
        if idx.size and (idx.min() < 0 or idx.max() >= self.particle_count):
            raise UserError(f"cut: particle index out of range 0..{self.particle_count - 1}")
        idx = idx[self.alive[idx]]
        if idx.size == 0:
            return self, 0
        alive = self.alive.copy()
        alive[idx] = False
        keep = alive[self.springs[:, 0]] & alive[self.springs[:, 1]]
        cell_alive = self.cell_alive.copy()
        if self.cell_count:
            cell_alive &= alive[self.cells].all(axis=1)
        new = dataclasses.replace(
            self,
            alive=alive,
            cell_alive=cell_alive,
            springs=self.springs[keep],
            rest_length=self.rest_length[keep],
            stiffness_scale=self.stiffness_scale[keep],
        )
        new._tables_without(self, keep)
        return new, int(idx.size)

    def _tables_without(self, old: Model, keep: np.ndarray) -> None:
        """The tables :meth:`rebuild_tables` would build, derived from ``old``'s (whose springs
        are this model's plus the ones ``keep`` drops): the lost springs' slots become "no
        spring", the kept ones are renumbered; the same arrays as a rebuild (a test compares
        them), in a fraction of its time (20^3 block: about 5 against 40 ms), so that a cut
        does not stall a frame."""
        spr_old = old.slot_spring
        newid = (np.cumsum(keep) - 1).astype(np.int32)
        nbr = np.empty_like(old.slot_neighbour)
        spr = np.empty_like(spr_old)
        _drop_springs(old.slot_neighbour, spr_old, keep, newid, nbr, spr)
        kept = spr >= 0
        sids = (spr[kk, has] for kk, has in enumerate(kept))
        slots = ((self.rest_length[sid], self.stiffness_scale[sid]) for sid in sids)
        if not self._set_slots(old.slot_directions, nbr, spr, slots):
            if old.uniform:  # cannot happen (losing springs keeps a slot uniform): rebuild
                self.rebuild_tables()
                return
            zero = np.zeros((), self.dtype)
            one = np.ones((), self.dtype)
            self.slot_rest_table = np.where(kept, old.slot_rest_table, zero)
            self.slot_stiffness_table = np.where(kept, old.slot_stiffness_table, one)
        self.refresh_frozen()
