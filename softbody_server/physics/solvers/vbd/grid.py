"""The sweeps' internal particle order: colour-major, so that a colour's neighbours sit at a
constant index offset and a colour is swept with contiguous SIMD loads.

A particle of colour ``c`` (coordinate parity, :func:`~.solver.colouring`) at grid point
``g`` has its neighbour along direction ``d`` at ``g + d``, of colour ``c ^ parity(d)``. Store
each colour's particles contiguously in lexicographic order of ``g >> 1`` (the order they
already have within a colour): on a full block with an even edge every colour is the same
``(n/2)^3`` sub-grid, so ``(g + d) >> 1 - g >> 1`` is one constant per (colour, direction) and
so is the index offset between a particle and its neighbour. On odd edges and carved (mesh)
lattices the offset is constant along a sub-grid row; :func:`physics.layout.build_runs` cuts
every (block, slot) pair into such runs, as it does for the explicit kernels.

Each colour is padded to whole blocks of ``vb`` slots (:func:`block_size`; padding slots have
no springs and never move), so that a parallel work item never straddles two colours. The
permutation is internal to the solver: it gathers its float64 iterate into this order before
the sweeps and scatters it back after them, so nothing outside the sweeps sees it.

The slots are visited in the lexicographic order of their lattice direction, which (particles
in lexicographic grid order) is the order of the neighbour's index: a particle's sum runs over
its springs in the same order as a CSR row sorted by neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from softbody_server.physics.layout import LANES, build_runs

# particles per work item of a colour sweep (9 accumulators x VB doubles, in L1); measured at
# 20^3, one thread, ms per 10 sweeps: 32 -> 11.1, 128 -> 7.6, 256 -> 7.1, 512 -> 6.8 (fewer,
# longer runs); 256 keeps two items per colour from 16^3 up, for two threads
VB = 256


def block_size(counts: np.ndarray) -> int:
    """Particles per work item: ``VB``, or the largest colour rounded up to whole SIMD vectors
    when that is smaller (a small body is not padded to 8 x 256: at 8^3 that was 4x the
    particle loops' work, 0.80 against 0.69 ms per frame)."""
    return int(min(VB, max(LANES, -(-int(counts.max(initial=1)) // LANES) * LANES)))


@dataclass
class SweepGrid:
    """The permuted topology of one model (see the module docstring).

    ``perm (Q,) int64``: particle at each slot (-1 padding); ``inv (P,) int64`` its inverse;
    ``gather (Q,) int64``: ``perm`` with padding read from particle 0; ``real (R,)``: the slots
    holding particles; ``blk_ptr (9,) int64`` the blocks of each colour; ``run_ptr, runs`` the
    constant-offset runs (``layout.build_runs``); ``bits (Q,) uint32`` bit k = has slot k;
    ``slot_rest (K,)`` [m] (uniform), ``rest, kscale (K, Q)`` (non-uniform, else (1, 1));
    ``uniform``; ``active (Q,) uint8`` (moves in the sweeps); ``order (A,) int32`` the active
    slots in colour order and ``group (A,) int32`` their body, for the translation step.
    """

    perm: np.ndarray
    inv: np.ndarray
    gather: np.ndarray
    real: np.ndarray
    blk_ptr: np.ndarray
    run_ptr: np.ndarray
    runs: np.ndarray
    bits: np.ndarray
    slot_rest: np.ndarray
    rest: np.ndarray
    kscale: np.ndarray
    uniform: bool
    active: np.ndarray
    order: np.ndarray
    group: np.ndarray
    lex: np.ndarray = None  # the model's slot of each of the grid's slots
    particle_grid: np.ndarray = None  # the model's, for :func:`refresh_grid`
    vb: int = VB  # particles per work item (:func:`block_size`)

    @property
    def size(self) -> int:
        return int(self.perm.shape[0])


def build_grid(model, active: np.ndarray, part_of: np.ndarray) -> SweepGrid:
    """The :class:`SweepGrid` of ``model`` (its live springs: ``model.slot_neighbour``) for the
    ``active (P,) bool`` particles, ``part_of (P,)`` the body of each particle."""
    P = model.particle_count
    g = np.asarray(model.particle_grid, np.int64) & 1
    colour = g[:, 0] | (g[:, 1] << 1) | (g[:, 2] << 2) if P else np.zeros(0, np.int64)
    by_colour = np.argsort(colour, kind="stable")
    counts = np.bincount(colour, minlength=8)
    vb = block_size(counts)
    blocks = (counts + vb - 1) // vb
    blk_ptr = np.zeros(9, np.int64)
    blk_ptr[1:] = np.cumsum(blocks)
    Q = int(blk_ptr[8]) * vb
    perm = np.full(max(Q, 1), -1, np.int64)
    start = np.concatenate([[0], np.cumsum(counts)])
    for c in range(8):
        base = int(blk_ptr[c]) * vb
        perm[base : base + counts[c]] = by_colour[start[c] : start[c + 1]]
    real = np.nonzero(perm >= 0)[0]
    inv = np.zeros(P, np.int64)
    inv[perm[real]] = real
    gather = np.where(perm >= 0, perm, 0)

    # slots in lexicographic order of their direction (= neighbour index order)
    dirs = np.asarray(model.slot_directions, np.int64)
    lex = np.lexsort((dirs[:, 2], dirs[:, 1], dirs[:, 0]))
    nbr0 = model.slot_neighbour[lex]  # (K, P) particle indices, self = no spring
    spr0 = model.slot_spring[lex]
    K = nbr0.shape[0]
    qs = np.arange(perm.shape[0], dtype=np.int64)
    nbr = np.tile(qs.astype(np.int32), (K, 1))
    has = np.zeros((K, perm.shape[0]), bool)
    if real.size:
        pr = perm[real]
        has[:, real] = spr0[:, pr] >= 0
        nbr[:, real] = np.where(has[:, real], inv[nbr0[:, pr]], real[None, :]).astype(np.int32)
    bits = np.zeros(perm.shape[0], np.uint32)
    for kk in range(K):
        bits |= has[kk].astype(np.uint32) << np.uint32(kk)
    nblk = perm.shape[0] // vb if Q else 1
    run_ptr, runs = build_runs(nbr, np.zeros((nblk, K), np.uint8), vb)

    # rest lengths and stiffness scales, float64 from the spring list
    rest_q = np.zeros((K, perm.shape[0]))
    scale_q = np.ones((K, perm.shape[0]))
    if real.size and model.spring_count:
        sid = spr0[:, perm[real]]
        ok = sid >= 0
        rest_q[:, real] = np.where(ok, model.rest_length[np.maximum(sid, 0)], 0.0)
        scale_q[:, real] = np.where(ok, model.stiffness_scale[np.maximum(sid, 0)], 1.0)
    slot_rest = np.zeros(K)
    uniform = True
    for kk in range(K):
        h = has[kk]
        if not h.any():
            continue
        r = rest_q[kk, h]
        slot_rest[kk] = r[0]
        if np.any(r != r[0]) or np.any(scale_q[kk, h] != 1.0):
            uniform = False
    if uniform:
        rest_q = np.zeros((1, 1))
        scale_q = np.ones((1, 1))

    grid = SweepGrid(perm, inv, gather, real, blk_ptr, run_ptr, runs, bits, slot_rest, rest_q,
                     scale_q, uniform, None, None, None, lex, model.particle_grid, vb)  # fmt: skip
    _set_active(grid, active, part_of)
    return grid


def _set_active(grid: SweepGrid, active: np.ndarray, part_of: np.ndarray) -> None:
    act = np.zeros(grid.size, np.uint8)
    if grid.real.size:
        act[grid.real] = active[grid.perm[grid.real]]
    grid.active = act
    grid.order = np.nonzero(act)[0].astype(np.int32)
    order = grid.order
    grid.group = part_of[grid.perm[order]].astype(np.int32) if order.size else np.zeros(0, np.int32)


@njit(cache=True, nogil=True)
def _slot_bits(slot_spring, lex, perm, old, bits) -> bool:
    """``bits[q]``: bit k set where particle ``perm[q]`` has a spring in slot ``lex[k]``;
    False as soon as one is not in ``old`` (a new spring)."""
    for q in range(perm.shape[0]):
        p = perm[q]
        if p < 0:
            continue
        b = np.uint32(0)
        for kk in range(lex.shape[0]):
            if slot_spring[lex[kk], p] >= 0:
                b |= np.uint32(1) << np.uint32(kk)
        if b & ~old[q]:
            return False
        bits[q] = b
    return True


def refresh_grid(grid: SweepGrid, model, active: np.ndarray, part_of: np.ndarray) -> bool:
    """Update ``grid`` in place for ``model`` when ``model`` only lost springs and particles
    (a cut: same lattice, same slots, no new spring): the slot bits and the active set change,
    while the order, the runs (a lost spring is a masked lane) and the rest lengths of the
    springs that remain stay. Returns False (nothing changed) when a full
    :func:`build_grid` is needed. 20^3: about 2 ms against 28 ms for the rebuild."""
    if (
        model.particle_grid is not grid.particle_grid
        or model.slot_spring.shape[0] != grid.lex.shape[0]
    ):
        return False
    bits = np.zeros(grid.size, np.uint32)
    if not _slot_bits(model.slot_spring, grid.lex, grid.perm, grid.bits, bits):
        return False  # a spring the grid does not have: rebuild
    grid.bits = bits
    _set_active(grid, active, part_of)
    return True
