"""The volume term's part of the parallel slot-table PCG (:func:`.kernels.be_solver`), race-free.

Per live cell ``q`` with corners ``vcells[q] (8,)``, ``Gv[q] (8, 3)`` = dJ/dx and
``W[q] = h^2 kappa V0`` (``physics.volume.volume_jacobians``) the matrix holds ``W g g^T``
(Gauss-Newton). Each product is two passes, no atomics: a ``prange`` over cells computes each
cell's scalar ``T[q] = W[q] (g_q . Y)`` (:func:`volume_cells`), then a ``prange`` over
particles gathers ``sum T[q] g_{q,k}`` over the (at most 8) cells of which the particle is
corner ``k`` (:func:`volume_gather`; ``vpc (8, P)``: that cell's row in the tables, -1 for
none). Every sum is formed by one thread in a fixed order, so the result does not depend on the
thread count. The passes are their own loops after the springs' (not folded into
:func:`.kernels._slot_product`'s particle loop: that changed the serial variant's compiled
spring arithmetic in the last bits) and the solve runs them only when ``vcells`` has rows, so
without the term the arithmetic is the spring-only one, bit for bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(inline="always")
def cell_dot(Y, vcells, Gv, q):
    """``g_q . Y`` over cell ``q``'s 8 corners."""
    gy = 0.0
    for kk in range(8):
        p = vcells[q, kk]
        gy += Gv[q, kk, 0] * Y[0, p] + Gv[q, kk, 1] * Y[1, p] + Gv[q, kk, 2] * Y[2, p]
    return gy


@njit(inline="always")
def volume_cells(Y, vcells, Gv, W, T):
    """Pass 1: ``T[q] = W[q] (g_q . Y)`` per cell; a ``prange`` loop over cells."""
    for q in prange(vcells.shape[0]):
        T[q] = W[q] * cell_dot(Y, vcells, Gv, q)


@njit(inline="always")
def volume_gather(p, vpc, Gv, T):
    """Pass 2 for particle ``p``: ``sum_k T[q_k] g_{q_k, k}`` over its cells ``q_k``."""
    ox = 0.0
    oy = 0.0
    oz = 0.0
    for kk in range(vpc.shape[0]):
        q = vpc[kk, p]
        if q >= 0:
            t = T[q]
            ox += t * Gv[q, kk, 0]
            oy += t * Gv[q, kk, 1]
            oz += t * Gv[q, kk, 2]
    return ox, oy, oz


@njit(inline="always")
def volume_system(V, vcells, Gv, W, vpc, T, D, R):
    """The term's part of the Jacobi diagonal, ``D += W g^2`` per corner, and of the right-hand
    side, ``R -= h^2 K_vol v = W g (g . v)``; cells, then a ``prange`` loop over particles."""
    volume_cells(V, vcells, Gv, W, T)
    for p in prange(vpc.shape[1]):
        for kk in range(vpc.shape[0]):
            q = vpc[kk, p]
            if q >= 0:
                w = W[q]
                for a in range(3):
                    D[a, p] += w * Gv[q, kk, a] * Gv[q, kk, a]
        ox, oy, oz = volume_gather(p, vpc, Gv, T)
        R[0, p] -= ox
        R[1, p] -= oy
        R[2, p] -= oz


@njit(inline="always")
def volume_product(Y, vcells, Gv, W, vpc, T, free, AP):
    """``AP += S sum_q W[q] g_q (g_q . Y)`` (filtered by ``free``): the term's part of the
    product; cells, then a ``prange`` loop over particles."""
    volume_cells(Y, vcells, Gv, W, T)
    for p in prange(vpc.shape[1]):
        ox, oy, oz = volume_gather(p, vpc, Gv, T)
        AP[0, p] += ox * free[0, p]
        AP[1, p] += oy * free[1, p]
        AP[2, p] += oz * free[2, p]


def corner_table(vcells: np.ndarray, P: int) -> np.ndarray | None:
    """``vpc (8, P) int32``: the row ``q`` of ``vcells (L, 8)`` of which particle ``p`` is corner
    ``k`` (-1: none), or None when some particle is corner ``k`` of two cells (the gather then
    cannot hold the term; the caller keeps the serial PCG)."""
    L = vcells.shape[0]
    vpc = np.full((8, P), -1, np.int32)
    rows = np.arange(L, dtype=np.int32)
    for k in range(8):
        if np.unique(vcells[:, k]).shape[0] != L:
            return None
        vpc[k, vcells[:, k]] = rows
    return vpc
