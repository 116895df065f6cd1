"""Body-body contacts inside the vbd solve (``[effects.collisions]``): the contact term's
penalty and Coulomb friction as part of the minimised incremental potential, evaluated in each
particle's local Newton step from the pair list (:mod:`softbody_server.physics.collide`), as
the floor is.

Per pair (p, q) of p's list row, ``r = x_p - x_q``, ``n = r / |r|``, ``u`` the pair's relative
displacement over the step (``(x_p - x_tp) - (x_q - x_tq)``), within the contact distance d:

    f_n = k_c (d - |r|) - (c_n / h) u.n   (the force kernel's f_n, with w = u / h),
    force on p  f_n n,  Hessian  (k_c + c_n / h) n n^T          (when f_n > 0: it never pulls),

the Gauss-Newton block of ``1/2 k_c (d - |r|)^2`` plus backward Euler's damping potential
``c_n / (2 h) (u.n)^2`` (the geometric part ``k_c (1 - d/|r|) (I - n n^T)`` is negative inside
d and dropped, so the block stays positive semi-definite). Friction is the force kernel's
Coulomb anchor (Cundall & Strack): the pair's anchor ``a`` as the step's start left it (the
explicit contact pass at x_t), ``s = P_t (r - a)``, ``f_t = -k_t s - (c_n / h) P_t u``, its
Hessian ``(k_t + c_n / h) (I - n n^T)``; above the cone ``|f_t| > mu f_n`` both are scaled by
``mu f_n / |f_t|`` (sliding: a force of magnitude ``mu f_n``; the scaled curvature majorises
the clamped force's). A pair with no anchor at the step's start (a new contact) has no
friction within the step; the next step's contact pass anchors it. ``f_n`` is the current
iterate's (lagged within each local step).

Race-freedom: a pair's partner may be of the particle's own colour (contacts do not follow the
lattice's parity), so partners are read from ``SX``, a snapshot of the colliding particles
taken at the start of each colour: Gauss-Seidel across colours, Jacobi within one, the same
result on any thread count (a within-colour pair is two 3x3 Newton steps against each other's
old position, which converges: the Jacobi split of an SPD matrix whose ``2 D - A`` is SPD).

The coarse translation step (``kernels._translate``) ignores the contacts, so a body touching
another body (``hold``) is not translated.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from softbody_server.physics.collide.slots import P_C, P_D, P_K, P_KT, P_MU
from softbody_server.physics.solvers.implicit_euler.pairs import anchor_friction

# columns of the contact parameters ``cpar`` (from the term's ``par``)
C_D, C_KC, C_CN, C_MU, C_KT = range(5)


@njit(inline="always")
def snapshot(X, con):
    """``SX[:, i] = X[:, rslot[i]]``: the colliding particles' positions (grid slots)."""
    rslot = con[5]
    SX = con[7]
    for i in prange(rslot.shape[0]):
        q = rslot[i]
        SX[0, i] = X[0, q]
        SX[1, i] = X[1, q]
        SX[2, i] = X[2, q]


@njit(inline="always")
def block_contacts(X, Xt, active, s, n, f, con):
    """The contacts' force and Hessian (module docstring) of the active particles
    ``s .. s + n`` added to ``f (9, VB)`` (layout as ``kernels._block_forces``)."""
    crow, rs, cnt, cslot, cprow, _, _, SX, act, ar, cpar, h = con
    d = cpar[C_D]
    d2 = d * d
    kc = cpar[C_KC]
    cnh = cpar[C_CN] / h
    mu = cpar[C_MU]
    kt = cpar[C_KT]
    for i in range(n):
        p = s + i
        row = crow[p]
        if row < 0 or not active[p]:
            continue
        for k in range(rs[row], rs[row] + cnt[row]):
            j = cprow[k]
            rx = X[0, p] - SX[0, j]
            ry = X[1, p] - SX[1, j]
            rz = X[2, p] - SX[2, j]
            r2 = rx * rx + ry * ry + rz * rz
            if r2 >= d2 or r2 == 0.0:
                continue
            r = math.sqrt(r2)
            nx = rx / r
            ny = ry / r
            nz = rz / r
            q = cslot[k]
            ux = X[0, p] - Xt[0, p] - (SX[0, j] - Xt[0, q])
            uy = X[1, p] - Xt[1, p] - (SX[1, j] - Xt[1, q])
            uz = X[2, p] - Xt[2, p] - (SX[2, j] - Xt[2, q])
            un = ux * nx + uy * ny + uz * nz
            fn = kc * (d - r) - cnh * un
            if fn <= 0.0:
                continue
            fx = fn * nx
            fy = fn * ny
            fz = fn * nz
            cv = kc + cnh
            ct = 0.0
            if mu > 0.0 and act[k]:
                gx, gy, gz, sc = anchor_friction(k, ar, rx, ry, rz, nx, ny, nz, ux, uy, uz, un,
                                                 kt, cnh, mu * fn)  # fmt: skip
                ct = (kt + cnh) * sc
                fx += gx
                fy += gy
                fz += gz
            # the force, and the Hessian cv n n^T + ct (I - n n^T), into the block's column
            cu = cv - ct
            f[0, i] += fx
            f[1, i] += fy
            f[2, i] += fz
            f[3, i] += ct + cu * nx * nx
            f[4, i] += ct + cu * ny * ny
            f[5, i] += ct + cu * nz * nz
            f[6, i] += cu * nx * ny
            f[7, i] += cu * nx * nz
            f[8, i] += cu * ny * nz


@njit(inline="always")
def touching(X, con, hold):
    """Rows with a pair within the contact distance at X; their bodies are marked in
    ``hold``. Returns how many rows."""
    _, rs, cnt, cslot, _, rslot, rgroup, _, _, _, cpar, _ = con
    d = cpar[C_D]
    for g in range(hold.shape[0]):
        hold[g] = 0
    d2 = d * d
    n = 0
    for i in range(rslot.shape[0]):
        p = rslot[i]
        for k in range(rs[i], rs[i] + cnt[i]):
            q = cslot[k]
            r2 = 0.0
            for a in range(3):
                r2 += (X[a, p] - X[a, q]) ** 2
            if r2 < d2:
                n += 1
                hold[rgroup[i]] = 1
                break
    return n


@njit(cache=True, nogil=True)
def pair_energy(X, surf, rs, cnt, nbr, act, ar, cpar):
    """The contacts' elastic energy [J] at X (``(3, P)`` particle order) over the pair list:
    ``1/2 k_c (d - r)^2`` per pair and its anchor spring ``1/2 k_t |s|^2`` (s within the cone of
    the elastic normal force), as ``collide.contact_pairs`` counts it (each pair is listed from
    both sides: half from each)."""
    d = cpar[C_D]
    kc = cpar[C_KC]
    kt = cpar[C_KT]
    mu = cpar[C_MU]
    e = 0.0
    for i in range(surf.shape[0]):
        p = surf[i]
        for k in range(rs[i], rs[i] + cnt[i]):
            q = nbr[k]
            rx = X[0, p] - X[0, q]
            ry = X[1, p] - X[1, q]
            rz = X[2, p] - X[2, q]
            r = math.sqrt(rx * rx + ry * ry + rz * rz)
            if r >= d or r == 0.0:
                continue
            pen = d - r
            e += 0.25 * kc * pen * pen
            if mu <= 0.0 or not act[k]:
                continue
            sx = rx - ar[k, 0]
            sy = ry - ar[k, 1]
            sz = rz - ar[k, 2]
            sn = (sx * rx + sy * ry + sz * rz) / r
            sx -= sn * rx / r
            sy -= sn * ry / r
            sz -= sn * rz / r
            smax = mu * kc * pen / kt
            e += 0.25 * kt * min(sx * sx + sy * sy + sz * sz, smax * smax)
    return e


class SweepContacts:
    """The sweep kernel's contact arguments for one :class:`ContactTerm` on one ``SweepGrid``:
    :meth:`args` at each step (after the term's contact pass at the step's start)."""

    def __init__(self):
        self._key = None
        self.none = (np.full(1, -1, np.int32), np.zeros(2, np.int32), np.zeros(1, np.int32),
                     np.zeros(1, np.int64), np.zeros(1, np.int32), np.zeros(0, np.int64),
                     np.zeros(0, np.int32), np.zeros((3, 1)), np.zeros(1, np.uint8),
                     np.zeros((1, 3)), np.zeros(5))  # fmt: skip

    def args(self, term, grid, h: float) -> tuple:
        """``con = (crow, rs, cnt, cslot, cprow, rslot, rgroup, SX, act, ar, cpar, h)``:
        ``crow (Q,)`` each grid slot's pair-list row (-1: none), ``rs, cnt`` the rows,
        ``cslot, cprow`` each list slot's partner as a grid slot and as a row, ``rslot,
        rgroup`` each row's slot and body, ``SX (3, R)`` the partners' snapshot, ``act, ar``
        the anchors, ``cpar`` (:func:`contact_parameters`), ``h`` [s]."""
        if term is None:
            return (*self.none, float(h))
        surf = term.surface_index
        key = (surf, grid.perm)
        if self._key is None or self._key[0] is not surf or self._key[1] is not grid.perm:
            self._key = key
            self.rslot = grid.inv[surf]
            self.crow = np.full(grid.size, -1, np.int32)
            self.crow[self.rslot] = np.arange(surf.shape[0], dtype=np.int32)
            self.rgroup = term.body_of[surf].astype(np.int32)
            self.SX = np.zeros((3, max(surf.shape[0], 1)))
        rs, cnt, nbr, act, ar = term._lists[0]
        cslot = grid.inv[nbr]
        cprow = term.anchor_row[nbr].astype(np.int32)
        return (self.crow, rs, cnt, cslot, cprow, self.rslot, self.rgroup, self.SX, act, ar,
                contact_parameters(term), float(h))  # fmt: skip

    def energy(self, term, X) -> float:
        """:func:`pair_energy` of ``term`` at ``X (3, P)`` (0 without a term)."""
        if term is None:
            return 0.0
        rs, cnt, nbr, act, ar = term._lists[0]
        return pair_energy(X, term.surface_index, rs, cnt, nbr, act, ar, contact_parameters(term))


def contact_parameters(term) -> np.ndarray:
    """``cpar (5,)``: the term's d, k_c, c_n, mu, k_t (the ``C_*`` columns)."""
    par = term.par
    return np.array([par[P_D], par[P_K], par[P_C], par[P_MU], par[P_KT]])
