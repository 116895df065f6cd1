"""Constant-offset runs: how the explicit kernels read a lattice's neighbours with SIMD loads.

The kernels loop over blocks of ``BLOCK`` particles and, per block, over the neighbour slots
``k``. A (block, slot) pair whose springs all join ``p`` to ``p + off[k]`` is *contiguous*
(``Model.block_mode``: full blocks in grid order). On a carved lattice (a mesh body) the index
offset of a neighbour changes from one grid row to the next, so few pairs are contiguous; but
within one row it is constant. :func:`build_runs` cuts every other (block, slot) pair into
*runs*: maximal stretches of consecutive particles whose springs in that slot all have the same
offset ``j - p``. Particles without that spring may sit inside a run (the kernel masks them with
``Model.slot_bits``, as it does on a contiguous block), but never at its ends, so every
``p + off`` a run reads is a particle index. A run is then a contiguous loop, like a block; its
loop is widened to a multiple of ``LANES`` (masked lanes) where that stays in bounds, because a
SIMD loop's scalar remainder costs several times its vector lanes.

Why runs and not a padded grid (the body's bounding box, or sparse tiles of it, with missing
particles masked): the padded lanes cost as much as real ones, and the bundled meshes fill their
bounding boxes poorly (``padded_fill``: bunny 0.36, torus 0.66, sphere 0.60 at resolution 40), so
a padded step would do 1.5-2.8x the work of the particles it moves, while runs keep exactly the
particle order the rest of the program uses (no mapping, same arithmetic: bit-identical).
"""

from __future__ import annotations

import numpy as np
from numba import njit

LANES = 8  # runs are widened to whole SIMD vectors (8 float32 / 2 x 4 float64 per AVX2 register)


@njit(cache=True, nogil=True)
def _emit(runs, r, s, n, P, i0, i1, o, lanes):
    """Row ``r`` of ``runs`` for the spring run ``i0 .. i1`` (block-local) of offset ``o``,
    widened to a multiple of ``lanes`` where the extra lanes stay inside the block and read
    particles (forward, else backward), so that the SIMD loop has no scalar remainder."""
    L = i1 - i0
    W = ((L + lanes - 1) // lanes) * lanes
    c0 = i0
    c1 = i1
    if i0 + W <= n and s + i0 + W - 1 + o < P:
        c1 = i0 + W
    elif i1 - W >= 0 and s + i1 - W + o >= 0:
        c0 = i1 - W
    runs[r, 0] = c0
    runs[r, 1] = c1 - c0
    runs[r, 2] = o
    runs[r, 3] = i0
    runs[r, 4] = i1


@njit(cache=True, nogil=True)
def _runs(nbr, mode, block, lanes, count_only, ptr, runs):
    K, P = nbr.shape
    nblk = mode.shape[0]
    r = 0
    for blk in range(nblk):
        s = blk * block
        e = min(P, s + block)
        for kk in range(K):
            if not count_only:
                ptr[blk * K + kk] = r
            if mode[blk, kk] != 0:
                continue
            start = -1
            last = -1
            cur = 0
            for p in range(s, e):
                j = nbr[kk, p]
                if j == p:
                    continue  # no spring: masked inside a run, never an end of one
                d = j - p
                if start >= 0 and d == cur:
                    last = p
                    continue
                if start >= 0:
                    if not count_only:
                        _emit(runs, r, s, e - s, P, start - s, last + 1 - s, cur, lanes)
                    r += 1
                start = p
                last = p
                cur = d
            if start >= 0:
                if not count_only:
                    _emit(runs, r, s, e - s, P, start - s, last + 1 - s, cur, lanes)
                r += 1
    if not count_only:
        ptr[nblk * K] = r
    return r


def build_runs(
    nbr: np.ndarray, mode: np.ndarray, block: int, lanes: int = LANES
) -> tuple[np.ndarray, np.ndarray]:
    """Runs of the (block, slot) pairs that are not contiguous (``mode == 0``).

    ``nbr (K, P) int32`` neighbour table (self = no spring); ``mode (nblocks, K) uint8``.
    Returns ``run_ptr (nblocks * K + 1,) int32`` (the runs of pair ``(blk, k)`` are rows
    ``run_ptr[blk * K + k] .. run_ptr[blk * K + k + 1]``) and ``runs (R, 5) int32`` rows
    ``(loop start, loop length, offset j - p, first, end)``, block-local: the springs are those
    of particles ``first .. end - 1``; the loop covers ``start .. start + length - 1``, widened
    to a multiple of ``lanes`` where that stays inside the block and every ``p + offset`` is a
    particle (the widened lanes are masked off: their term is exactly zero).
    """
    nbr = np.ascontiguousarray(nbr, np.int32)
    mode = np.ascontiguousarray(mode, np.uint8)
    K = nbr.shape[0]
    ptr = np.zeros(mode.shape[0] * K + 1, np.int32)
    none = np.zeros((1, 5), np.int32)
    R = _runs(nbr, mode, block, lanes, True, ptr, none)
    runs = np.zeros((max(R, 1), 5), np.int32)  # one dummy row keeps the array non-empty
    _runs(nbr, mode, block, lanes, False, ptr, runs)
    return ptr, runs


def padded_fill(particle_grid: np.ndarray) -> float:
    """Particles over the cells of their bounding box: the work a padded dense layout would
    spend on real particles (1 for a full block)."""
    g = np.asarray(particle_grid, np.int64)
    if g.size == 0:
        return 1.0
    return float(len(g) / np.prod(g.max(axis=0) - g.min(axis=0) + 1))
