"""The volume term's step tables (``physics.volume``): where each cell's gradient matrix is
written, and where each particle reads its (at most 8) cells'.

The cell pass walks the cells filed under their corner-0 particle ``p0`` in *runs* whose corners
sit at constant index offsets (:func:`cell_layout`); cell ``p0``'s gradient matrix goes to
column ``PAD + p0`` of ``G``. The gather then reads, for particle ``p``, the column of the cell
of which ``p`` is corner ``k`` as ``p + o_k`` with ``o_k`` constant along a *segment* of
particles (:func:`gather_layout`), so its loads are contiguous SIMD loads; a corner without a
cell reads a zero column (``0 .. PAD``, a hole of a run, or the zero tail ``PAD + P ..``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

ROW = 256  # cells per row of the cell table (a parallel work item)
RUN_GAP = 256  # particles without a cell a run may cross (they cost a cell each)


def cell_layout(cells, idx, det, coef, P):
    """The cell pass's tables for the live cells ``idx``: each cell filed under its corner-0
    particle ``p0``; *runs* of consecutive ``p0`` whose corners share one offset vector
    (a grid row, a whole block lattice in grid order), crossing up to ``RUN_GAP`` particles
    without a cell (computed with zero coefficient, so a block is one run), cut into rows of
    ``ROW`` cells for the parallel loop. The cell of ``p0`` has ``G`` column ``PAD + p0``
    (``PAD`` at least 1 and at least every offset, so that the gather's columns
    ``PAD + p - o_k`` are never negative).

    ``det (C,)``: each cell's ``det D_m``, ``coef (C,)`` its ``kappa V0``. Returns ``rows (R, 4)``
    (first p0, count, run, its G column), ``offs (runs, 8)``, ``RD (P,)`` (``1 / det D_m``
    of the cell with corner 0 at p; 0: none), ``CR (P,)`` (its ``kappa V0 / det D_m``; 0:
    none), ``pcT (8, P)`` (the G column of the cell of which p is corner k, 0: none) and
    ``PAD``."""
    RD = np.zeros(P)
    CR = np.zeros(P)
    pcT = np.zeros((8, P), np.int64)
    if idx.size == 0:
        return np.zeros((0, 4), np.int64), np.zeros((1, 8), np.int64), RD, CR, pcT, 1
    c = cells[idx].astype(np.int64)
    p0 = c[:, 0]
    order = np.argsort(p0, kind="stable")
    c, p0, idx = c[order], p0[order], idx[order]
    O = c - p0[:, None]
    pad = max(1, int(O.max()))
    RD[p0] = 1.0 / det[idx]
    CR[p0] = coef[idx] / det[idx]
    for k in range(8):
        pcT[k, c[:, k]] = p0 + pad
    # a run breaks where the offsets change or the gap exceeds RUN_GAP; the holes between two
    # cells of one run read corners p + o, in range because both cells' corners are
    brk = np.ones(p0.shape[0], bool)
    brk[1:] = (O[1:] != O[:-1]).any(axis=1) | (p0[1:] - p0[:-1] - 1 > RUN_GAP)
    starts = np.flatnonzero(brk)
    ends = np.append(starts[1:], p0.shape[0]) - 1  # last cell of each run
    offs = O[starts]
    rows = [(s, min(ROW, int(p0[e]) + 1 - s), i, s + pad)
            for i, (f, e) in enumerate(zip(starts, ends, strict=True))
            for s in range(int(p0[f]), int(p0[e]) + 1, ROW)]  # fmt: skip
    return np.array(rows, np.int64).reshape(-1, 4), offs, RD, CR, pcT, pad


def gather_layout(pcT, pad, block):
    """The gather's segments: per block of ``block`` particles, stretches of particles along
    which each corner's column offset ``pcT[k, p] - p`` is constant (see
    :func:`_segments`). ``G`` needs ``pad + P + block`` columns (the zero tail). Returns
    ``gptr (nblocks + 1,)`` and ``gseg (S, 10)``."""
    P = pcT.shape[1]
    written = np.zeros(pad + P + block, np.bool_)  # the G columns of a live cell
    written[pcT[pcT > 0]] = True
    gseg = _segments(np.ascontiguousarray(pcT, np.int64), written, pad + P, block)
    blk = gseg[:, 10] // block
    nblk = (P + block - 1) // block
    gptr = np.searchsorted(blk, np.arange(nblk + 1)).astype(np.int64)
    return gptr, np.ascontiguousarray(gseg[:, :10])


@njit(cache=True)
def _segments(pcT, written, zbase, block):  # pragma: no cover - compiled
    """Greedy segments (first i in the block, count, o_0 .. o_7, first particle): a segment
    grows while every corner ``k`` of the next particle ``p`` agrees with it: a cell at column
    ``p + o_k``, or no cell and column ``p + o_k`` unwritten. A corner no particle of the
    segment has a cell at reads the zero tail ``zbase ..`` (``o_k = zbase - first``). The first
    time a corner's offset is fixed, the segment's earlier particles (which had no cell there)
    are checked to read unwritten columns."""
    P = pcT.shape[1]
    ncol = written.shape[0]
    out = np.empty((P, 11), np.int64)
    ns = 0
    v = np.empty(8, np.int64)
    nv = np.empty(8, np.int64)
    for b0 in range(0, P, block):
        end = min(P, b0 + block)
        st = b0
        v[:] = -1
        p = b0
        while p <= end:
            ok = p < end
            if ok:
                nv[:] = v
                for k in range(8):
                    w = pcT[k, p]
                    if w > 0:
                        d = w - p
                        if nv[k] < 0:
                            for pp in range(st, p):
                                if written[pp + d]:
                                    ok = False
                                    break
                            nv[k] = d
                        elif nv[k] != d:
                            ok = False
                    elif nv[k] >= 0:
                        c = p + nv[k]
                        if c >= ncol or written[c]:
                            ok = False
                    if not ok:
                        break
            if ok:
                v[:] = nv
                p += 1
                continue
            # close the segment st .. p (p == end, or p does not fit: it starts the next)
            out[ns, 0] = st - b0
            out[ns, 1] = p - st
            for k in range(8):
                out[ns, 2 + k] = v[k] if v[k] >= 0 else zbase - st
            out[ns, 10] = st
            ns += 1
            if p == end:
                break
            st = p
            v[:] = -1
    return out[:ns]


def block_pieces(rows, P, block):
    """The cell rows cut at block boundaries and listed by block, for a step that walks the
    blocks in order on one thread (``solvers.explicit.kernel``'s ``ORDER``): block ``b`` computes
    the cells filed under its own particles (``pieces[cptr[b] .. cptr[b + 1]]``) just before it
    gathers. A cell ``p0`` is read by the particles ``p0 + o`` (``0 <= o <= PAD``), so every cell
    a block reads was written by it or by one of the ``PAD / block`` blocks before it, a moment
    ago: in L2, where a whole-body pass first leaves the table in L3. Returns ``pieces (Q, 4)``
    (rows' format) and ``cptr (nblocks + 1,)``."""
    nblk = max(1, (P + block - 1) // block)
    pieces = []
    for b, L, ro, col in rows.tolist():
        a = b
        while a < b + L:
            z = min(b + L, (a // block + 1) * block)
            pieces.append((a, z - a, ro, col + a - b))
            a = z
    pieces = np.array(pieces, np.int64).reshape(-1, 4)
    cptr = np.searchsorted(pieces[:, 0] // block, np.arange(nblk + 1)).astype(np.int64)
    return np.ascontiguousarray(pieces), cptr
