"""Constant-offset runs: how the explicit kernels read a lattice's neighbours with SIMD loads.

The kernels loop over blocks of ``BLOCK`` particles and, per block, over groups of neighbour
slots (:func:`slot_groups`: three slots in one loop, each lane computing one spring of each). On
a full block in grid order every slot's neighbour is at one index offset ``j - p`` over the whole
block; on a carved lattice (a mesh body) the offset changes from one grid row to the next, but
within a row it is constant. :func:`build_group_runs` cuts every (block, group) pair into
*runs*: maximal stretches of consecutive particles whose springs in each member slot have one
offset per member. Particles without a member's spring may sit inside a run (the kernel masks
them with ``Model.slot_bits``), but a run starts and ends on a spring, and every ``p + offset``
its loop reads is a particle index. A run is then a contiguous loop; it is widened to a
multiple of ``GLANES`` (masked lanes) where that stays in bounds, so that the loop has no
scalar or half-width remainder (which costs several times a vector lane, and rounds 1/sqrt
differently).

Why groups: a run's fixed cost (loop set-up, index loads, the branch mispredicted at its end)
is paid once for three springs per particle, and the force accumulators are loaded and stored
once for three terms. The members of a group read the same neighbouring row (they differ only
along the row axis), so their runs break at the same particles. Measured on the Zen 5 EPYC with
one thread (fused step, ms per substep, min): bunny 40 0.250 -> 0.154, sphere 40 0.637 ->
0.379, 47^3 block 1.02 -> 0.67, against one slot per loop.

Why runs and not a padded grid (the body's bounding box, or sparse tiles of it, with missing
particles masked): the padded lanes cost as much as real ones, and the bundled meshes fill their
bounding boxes poorly (``padded_fill``: bunny 0.36, torus 0.66, sphere 0.60 at resolution 40), so
a padded step would do 1.5-2.8x the work of the particles it moves, while runs keep exactly the
particle order the rest of the program uses (no mapping).

:func:`build_runs` (one slot per run) is the layout of the VBD sweeps (``solvers/vbd/grid.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

LANES = 8  # runs are widened to whole SIMD vectors (8 float32 / 2 x 4 float64 per AVX2 register)


@njit(cache=True, nogil=True)
def _widen(s, n, i0, i1, lo, hi, lanes):
    """The loop ``c0 .. c1`` of the run ``i0 .. i1`` (block-local, block of ``n`` from ``s``):
    widened to a multiple of ``lanes`` where the extra lanes stay inside the block and their
    particles ``s + i`` within ``lo .. hi`` (forward, else backward), else the run itself."""
    W = ((i1 - i0 + lanes - 1) // lanes) * lanes
    if i0 + W <= n and s + i0 + W - 1 <= hi:
        return i0, i0 + W
    if i1 - W >= 0 and s + i1 - W >= lo:
        return i1 - W, i1
    return i0, i1


@njit(cache=True, nogil=True)
def _emit(runs, r, s, n, P, i0, i1, o, lanes):
    """Row ``r`` of ``runs`` for the spring run ``i0 .. i1`` (block-local) of offset ``o``,
    widened to a multiple of ``lanes`` where the extra lanes stay inside the block and read
    particles, so that the SIMD loop has no scalar remainder."""
    c0, c1 = _widen(s, n, i0, i1, -o, P - 1 - o, lanes)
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


GROUP = 3  # slots per group run: consecutive slots 3g, 3g+1, 3g+2 share one loop
GLANES = 16  # group runs are widened to whole AVX-512 float32 vectors (2 x 8 float64)


@njit(cache=True, nogil=True)
def _gemit(runs, r, s, n, P, i0, i1, offs, lanes):
    """Row ``r`` of the group ``runs``: springs of block-local particles ``i0 .. i1`` at member
    offsets ``offs``, the loop widened to a multiple of ``lanes`` where every member's read stays
    a particle and the loop inside the block (forward, else backward)."""
    lo = np.int64(0)
    hi = np.int64(P - 1)
    for m in range(offs.shape[0]):
        lo = max(lo, -offs[m])
        hi = min(hi, P - 1 - offs[m])
    c0, c1 = _widen(s, n, i0, i1, lo, hi, lanes)
    runs[r, 0] = c0
    runs[r, 1] = c1 - c0
    runs[r, 2] = i0
    runs[r, 3] = i1
    for m in range(offs.shape[0]):
        runs[r, 4 + m] = offs[m]


@njit(cache=True, nogil=True)
def _gruns(nbr, groups, block, lanes, count_only, ptr, runs):
    K, P = nbr.shape
    G = groups.shape[0]
    nblk = (P + block - 1) // block
    cur = np.zeros(GROUP, np.int64)  # member offsets of the open run (0 = not yet set)
    got = np.zeros(GROUP, np.bool_)
    r = 0
    for blk in range(nblk):
        s = blk * block
        e = min(P, s + block)
        for g in range(G):
            if not count_only:
                ptr[blk * G + g] = r
            start = -1
            last = -1
            for p in range(s, e):
                joins = start >= 0
                spring = False
                for m in range(GROUP):
                    kk = groups[g, m]
                    if kk < 0 or nbr[kk, p] == p:
                        # no spring: this member's lane reads p + cur[m], which must be a particle
                        if got[m] and not 0 <= p + cur[m] < P:
                            joins = False
                        continue
                    spring = True
                    d = nbr[kk, p] - p
                    if got[m]:
                        joins = joins and d == cur[m]
                    else:
                        joins = joins and start + d >= 0  # the run's earlier lanes read at d too
                if not spring:
                    continue  # masked inside a run, never an end of one
                if not joins:
                    if start >= 0:
                        if not count_only:
                            _gemit(runs, r, s, e - s, P, start - s, last + 1 - s, cur, lanes)
                        r += 1
                    start = p
                    got[:] = False
                    cur[:] = 0
                for m in range(GROUP):
                    kk = groups[g, m]
                    if kk >= 0 and nbr[kk, p] != p:
                        got[m] = True
                        cur[m] = nbr[kk, p] - p
                last = p
            if start >= 0:
                if not count_only:
                    _gemit(runs, r, s, e - s, P, start - s, last + 1 - s, cur, lanes)
                r += 1
                got[:] = False
                cur[:] = 0
    if not count_only:
        ptr[nblk * G] = r
    return r


def slot_groups(dirs: np.ndarray, off: np.ndarray) -> np.ndarray:
    """The slots in groups of ``GROUP`` (``(G, GROUP) int32``, -1 = no member).

    A lattice stores its particles row by row: the row axis is the one whose unit slot has index
    offset +1. Slots that differ only along it (``(dx, dy, -1 .. 1)`` for rows along z) read the
    same neighbouring row, so their offsets change at the same particles and their runs break
    together: they form one group. The slots left over (groups of fewer) are packed in slot
    order."""
    dirs = np.asarray(dirs, np.int64)
    K = len(dirs)
    unit = [a for a in range(3) if any((dirs[k] == np.eye(3, dtype=np.int64)[a]).all()
                                       and off[k] == 1 for k in range(K))]  # fmt: skip
    full, rest = [], []
    if unit:
        keys = {}
        for k in range(K):
            across = tuple(np.delete(dirs[k], unit[0]))
            keys.setdefault(across, []).append(k)
        for ks in keys.values():
            (full if len(ks) == GROUP else rest).append(ks)
    else:
        rest = [[k] for k in range(K)]
    flat = [k for ks in rest for k in ks]
    groups = full + [flat[i : i + GROUP] for i in range(0, len(flat), GROUP)]
    out = np.full((len(groups), GROUP), -1, np.int32)
    for g, ks in enumerate(groups):
        out[g, : len(ks)] = ks
    return out


def build_group_runs(
    nbr: np.ndarray, groups: np.ndarray, block: int, lanes: int = GLANES
) -> tuple[np.ndarray, np.ndarray]:
    """Runs of slot groups (:func:`slot_groups`): the members of a group share one loop.

    ``nbr (K, P) int32`` neighbour table (self = no spring); ``groups (G, GROUP) int32``.
    Returns ``run_ptr (nblocks * G + 1,) int32`` (the runs of block ``blk``, group ``g`` are rows
    ``run_ptr[blk * G + g] .. run_ptr[blk * G + g + 1]``) and ``runs (R, 4 + GROUP) int32`` rows
    ``(loop start, loop length, first, end, offset of member 0, 1, 2)``, block-local: the springs
    are those of particles ``first .. end - 1``, each member's at its one offset ``j - p`` (0
    where the run has none of that slot's springs); the loop covers ``start .. start + length -
    1``, widened to a multiple of ``lanes`` where that stays inside the block and every member's
    ``p + offset`` is a particle. A full block is one run per group. Within a pair the runs are
    in the order 0, 2, 4, ..., 1, 3, ... along the block (see below).
    """
    nbr = np.ascontiguousarray(nbr, np.int32)
    groups = np.ascontiguousarray(groups, np.int32)
    P = nbr.shape[1]
    G = groups.shape[0]
    ptr = np.zeros((P + block - 1) // block * G + 1, np.int32)
    none = np.zeros((1, 4 + GROUP), np.int32)
    R = _gruns(nbr, groups, block, lanes, True, ptr, none)
    runs = np.zeros((max(R, 1), 4 + GROUP), np.int32)
    _gruns(nbr, groups, block, lanes, False, ptr, runs)
    # each pair's runs in the order 0, 2, 4, ..., 1, 3, ...: consecutive runs overlap where they
    # were widened, and a run's first force load then partly overlaps the last store of the run
    # before it, which the store cannot forward (the load waits for the store to reach the
    # cache); taken apart, they are far from each other. A particle's term of a group comes from
    # its one run whatever the order (the overlapping lanes are masked: exactly zero), so the
    # forces are the same; 1-2.5 % off the bunny at 40 (scripts/bench_mesh_kernel.py).
    pair = np.repeat(np.arange(len(ptr) - 1), np.diff(ptr))
    rank = np.arange(R) - ptr[pair]
    runs[:R] = runs[np.lexsort((rank, rank % 2, pair))]
    return ptr, runs


def cut_group_runs(
    run_ptr: np.ndarray, runs: np.ndarray, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """The same group runs cut into loops of at most ``width`` particles (same springs, same
    masks): a layout with more, shorter runs, for tests and ``scripts/bench_runs.py``."""
    ptr, rows = [0], []
    for pair in range(len(run_ptr) - 1):
        for r in range(run_ptr[pair], run_ptr[pair + 1]):
            c0, n, *rest = (int(v) for v in runs[r])
            rows += [(a, min(width, c0 + n - a), *rest) for a in range(c0, c0 + n, width)]
        ptr.append(len(rows))
    out = np.array(rows, np.int32).reshape(-1, runs.shape[1])
    return np.array(ptr, np.int32), out if len(out) else np.zeros((1, runs.shape[1]), np.int32)
