"""The body-body contact term inside the implicit-euler solve (``[effects.collisions]``).

The contact forces (:mod:`softbody_server.physics.collide`) enter the right-hand side at (x, v)
as before; their stiffness and damping now also enter the matrix, so stiff contacts are treated
implicitly like the springs. Per pair (p, q) in contact (``r = |x_p - x_q| < d`` and the normal
force ``f_n = k_c (d - r) - c_n w_n > 0``, as the force kernel decides), with ``n`` the unit
normal, the Gauss-Newton block of the penalty ``1/2 k_c (d - r)^2`` is ``k_c n n^T``: its
geometric part ``k_c (1 - d / r) (I - n n^T)`` is negative for every pair in contact (r < d) and
dropped, so the matrix stays positive semi-definite. The normal damping adds ``c_n n n^T``. A
pair whose Coulomb anchor sticks (the force kernel's ``act = 2``: neither the cone nor the
force limit clamped it) adds its tangential spring ``k_t (I - n n^T)`` and damping
``c_n (I - n n^T)``; a sliding pair's friction (bounded by ``mu f_n``) stays explicit. So

    (h B_c + h^2 K_c) = CA n n^T + CT (I - n n^T),   CA = h c_n + h^2 k_c,   CT = h c_n + h^2 k_t

(CT = 0 unless sticking), and ``K_c v`` of the right-hand side uses ``k_c``, ``k_t``.

The coefficients are tabulated per pair-list slot (:func:`contact_table`, after every force
evaluation, from the same (x, v) and anchors), and gathered per particle from its own list row
(both sides of a pair are listed with exactly negated differences): the diagonal, the
right-hand side and every product write only their own particle's column, race-free in the
parallel solve, and the matrix is exactly symmetric. Without the term the tables are empty and
the loops do nothing.

Pairs enter and leave the matrix by the sign of their backward-Euler force at the end of the
step (:func:`contact_active_set`, after each solve, with the floor's new contacts): a pair the
step separates does not pull, and a new contact the step presses pushes within the step.

Contacts stiffer than the material are treated so (backward Euler). Contacts as stiff as the
material or softer (the default k_c = k) are LAGGED (:func:`lag`, theta = :data:`LAG`): the
pair's force is the kernel's at the step's start plus ``theta`` times backward Euler's
correction for the step's change of velocity,

    f+ = f(x, v) - theta (h k_c + c_n) (w+ - w),   matrix  theta (h c_n + h^2 k_c) n n^T,

no ``K v`` term on the right-hand side (and a sticking anchor likewise with k_t). On one pair
(``a = h^2 k_c / mu``) this is symplectic Euler with the stiffness ``k_c / (1 + theta a)``: no
numerical dissipation (backward Euler's amplitude factor per step is ``1 / sqrt(1 + a)``),
stable at any step for theta >= 1/4, and the same equilibrium. Backward Euler at k_c = k made a
block's impacts on a particle plate's bumps too inelastic (tests/test_collisions.py::
test_body_on_an_inclined_body_slides_with_coulomb_acceleration, 7 substeps: the frictionless
slide 6.02 instead of explicit forces' 6.19 m/s^2, so friction seemed to take 3.44 instead of
3.76); lagged it slides at 6.20. Only the pairs the kernel pushed are in the matrix; one the
step would make pull (``f+ < 0``) leaves it and keeps its kernel force (what an explicit
force would do), and a new contact enters at the next force evaluation.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from softbody_server.physics.collide.slots import P_C, P_D, P_K, P_KT, P_M, P_MU

STICK = 2  # the force kernel's anchor flag of a sticking pair


LAG = 0.5  # theta of the lagged treatment (module docstring); >= 1/4: stable at any step


def lag(kc: float, k: float) -> float:
    """The treatment of contacts of stiffness ``kc`` on a material of stiffness ``k``: 0 =
    backward Euler (stiffer than the material), else the lagged treatment's theta."""
    return 0.0 if kc > k else LAG


def in_solve(kc: float, k: float) -> bool:
    """Whether contacts of stiffness ``kc`` [N/m] go into the solve on a material of spring
    stiffness ``k``: always (backward Euler or lagged, :func:`lag`); tests replace it to
    compare with explicit contact forces (``timestep.contact_substeps`` keeps the substep bound
    of ``min(kc, k)``)."""
    return True


# columns of the per-slot table CC: the matrix's current coefficients (0-3), the pair's forces
# (4-8), its full coefficients (9-11, 15), whether the force kernel applied a force (12),
# whether the pair is in the matrix (13), the linearised force's constant (14)
C_CA, C_CT, C_KN, C_KT, C_E, C_FN, C_G, C_CA0, C_CT0, C_KT0, C_COUNTED, C_ON, C_C0, C_KN0 = (
    0, 1, 2, 3, 4, 5, 6, 9, 10, 11, 12, 13, 14, 15)  # fmt: skip
WIDTH = 16


@njit(inline="always")
def anchor_friction(k, ar, rx, ry, rz, nx, ny, nz, wx, wy, wz, wn, kt, c, limit):
    """List slot k's anchor force ``g = -k_t P_t (r - a) - c P_t w`` (``r`` the pair's
    relative position, ``n`` its normal, ``w`` a relative velocity or displacement with normal
    part ``wn``), scaled into the cone ``|g| <= limit``: ``(gx, gy, gz, scale)`` (scale 1
    within it)."""
    sx = rx - ar[k, 0]
    sy = ry - ar[k, 1]
    sz = rz - ar[k, 2]
    sn = sx * nx + sy * ny + sz * nz
    gx = -kt * (sx - sn * nx) - c * (wx - wn * nx)
    gy = -kt * (sy - sn * ny) - c * (wy - wn * ny)
    gz = -kt * (sz - sn * nz) - c * (wz - wn * nz)
    gm = math.sqrt(gx * gx + gy * gy + gz * gz)
    sc = 1.0
    if gm > limit:
        sc = limit / gm
        gx *= sc
        gy *= sc
        gz *= sc
    return gx, gy, gz, sc


@njit(cache=True, nogil=True, fastmath=True, parallel=True)
def contact_table(surf, X, V, par, rs, cnt, nbr, act, ar, h, lag, NC, CC):
    """Per list slot k of row i (particle ``surf[i]``, partner ``nbr[k]``): the unit normal
    ``NC[k] (3,)`` and the coefficients ``CC[k] (WIDTH,)`` (the ``C_*`` columns), from (X, V),
    the force kernel's parameters ``par``, its anchor flags ``act`` and anchors ``ar``. Every
    listed pair is a candidate (zeros: coincident); those the force kernel pushed
    (``f_n > 0``) start in the matrix, the others (not yet within d, or separating) out of it;
    ``g (3)`` is the friction force the kernel applied (:mod:`this module <.pairs>`)."""
    d = par[P_D]
    kc = par[P_K]
    cn = par[P_C]
    kt = par[P_KT]
    mu = par[P_MU]
    fric = mu > 0.0
    ca = h * cn + h * h * kc
    if lag > 0.0:
        ca = lag * (h * cn + h * h * kc)
    for i in prange(surf.shape[0]):
        p = surf[i]
        for k in range(rs[i], rs[i] + cnt[i]):
            q = nbr[k]
            for c in range(WIDTH):
                CC[k, c] = 0.0
            rx = X[0, p] - X[0, q]
            ry = X[1, p] - X[1, q]
            rz = X[2, p] - X[2, q]
            r2 = rx * rx + ry * ry + rz * rz
            if r2 == 0.0:
                continue
            r = math.sqrt(r2)
            nx = rx / r
            ny = ry / r
            nz = rz / r
            NC[k, 0] = nx
            NC[k, 1] = ny
            NC[k, 2] = nz
            wx = V[0, p] - V[0, q]
            wy = V[1, p] - V[1, q]
            wz = V[2, p] - V[2, q]
            wn = wx * nx + wy * ny + wz * nz
            fn = kc * (d - r) - cn * wn
            if lag > 0.0:
                # lagged: the kernel's force less (CA / h) times the step's change of the
                # normal velocity; only pairs the kernel pushed (see contact_active_set)
                if r >= d or fn <= 0.0:
                    continue
                CC[k, C_E] = fn + (ca / h) * wn  # f+ = C_E - (CA / h) w+
                CC[k, C_CA0] = CC[k, C_CA] = ca
                CC[k, C_COUNTED] = CC[k, C_ON] = 1.0
                if fric and act[k] == STICK:
                    CC[k, C_CT] = CC[k, C_CT0] = lag * (h * cn + h * h * kt)
                continue
            CC[k, C_E] = kc * (d - r)
            CC[k, C_CA0] = ca
            CC[k, C_C0] = kc * (d - r) - (ca / h) * wn
            if r >= d or fn <= 0.0:
                continue  # no force now: out of the matrix until the step would press it
            CC[k, C_COUNTED] = 1.0
            CC[k, C_ON] = 1.0
            CC[k, C_CA] = ca
            CC[k, C_KN] = CC[k, C_KN0] = kc
            CC[k, C_FN] = fn
            if not (fric and act[k]):
                continue
            if act[k] == STICK:
                CC[k, C_CT] = CC[k, C_CT0] = h * cn + h * h * kt
                CC[k, C_KT] = CC[k, C_KT0] = kt
            # the kernel's friction force: -k_t s - c_n w_t within the cone, s = P_t (r - a)
            gx, gy, gz, _ = anchor_friction(k, ar, rx, ry, rz, nx, ny, nz, wx, wy, wz, wn, kt, cn,
                                            mu * fn)  # fmt: skip
            CC[k, C_G] = gx
            CC[k, C_G + 1] = gy
            CC[k, C_G + 2] = gz


@njit(inline="always")
def _pair_term(Y, p, q, k, NC, ca, ct):
    """``(ca n n^T + ct (I - n n^T)) (Y_p - Y_q)`` of slot k."""
    wx = Y[0, p] - Y[0, q]
    wy = Y[1, p] - Y[1, q]
    wz = Y[2, p] - Y[2, q]
    nx = NC[k, 0]
    ny = NC[k, 1]
    nz = NC[k, 2]
    cu = (ca - ct) * (nx * wx + ny * wy + nz * wz)
    return cu * nx + ct * wx, cu * ny + ct * wy, cu * nz + ct * wz


@njit(inline="always")
def _contact_system(V, surf, rs, cnt, nbr, NC, CC, s, D, KV):
    """The contacts' Jacobi diagonal into ``D`` and ``s K_c v`` into ``KV`` (the serial solve:
    ``s = 1`` into its ``K v`` accumulator; the parallel one: ``s = -h^2`` into ``R``)."""
    for i in prange(surf.shape[0]):
        p = surf[i]
        d0 = d1 = d2 = 0.0
        t0 = t1 = t2 = 0.0
        for k in range(rs[i], rs[i] + cnt[i]):
            ca = CC[k, 0]
            if ca == 0.0:
                continue
            ct = CC[k, 1]
            nx = NC[k, 0]
            ny = NC[k, 1]
            nz = NC[k, 2]
            d0 += ct + (ca - ct) * nx * nx
            d1 += ct + (ca - ct) * ny * ny
            d2 += ct + (ca - ct) * nz * nz
            ax, ay, az = _pair_term(V, p, nbr[k], k, NC, CC[k, 2], CC[k, 3])
            t0 += ax
            t1 += ay
            t2 += az
        D[0, p] += d0
        D[1, p] += d1
        D[2, p] += d2
        KV[0, p] += s * t0
        KV[1, p] += s * t1
        KV[2, p] += s * t2


@njit(inline="always")
def _contact_product(Y, surf, rs, cnt, nbr, NC, CC, free, AP):
    """``AP += S (h B_c + h^2 K_c) Y`` (filtered by ``free``), gathered per particle."""
    for i in prange(surf.shape[0]):
        p = surf[i]
        o0 = o1 = o2 = 0.0
        for k in range(rs[i], rs[i] + cnt[i]):
            ca = CC[k, 0]
            if ca == 0.0:
                continue
            ax, ay, az = _pair_term(Y, p, nbr[k], k, NC, ca, CC[k, 1])
            o0 += ax
            o1 += ay
            o2 += az
        AP[0, p] += o0 * free[0, p]
        AP[1, p] += o1 * free[1, p]
        AP[2, p] += o2 * free[2, p]


@njit(cache=True, nogil=True, fastmath=True, parallel=True)
def contact_active_set(surf, rs, cnt, nbr, NC, CC, V, DV, h, mass, lag, F):
    """After a solve: the pairs in the matrix are those whose backward-Euler normal force at
    the end of the step, linearised at x,

        f+ = k_c (d - r - h w+) - c_n w+ = k_c (d - r) - (CA / h) w+

    (``w+`` the normal relative velocity ``V + DV`` at the end of the step), is positive: the
    linearised penalty extends past the contact distance, where the true force is 0 (without
    this a sliding or separating pair was held back), and a pair the step would press inside d
    that the force kernel did not push yet (a new contact) must push within this step (without
    this an impact at one substep stored far more energy in the penetration than it had).
    A pair leaving the matrix takes its forces out of ``F`` (the kernel's ``f_n n + g``, or
    the constant ``c0 n`` of a new contact), one entering puts them in: the step's contact
    force is then ``f+ n`` (and its friction) or 0, as backward Euler's complementarity asks.
    A pair the kernel pushed keeps, when it leaves, the part of its push (and friction) that
    returns its stored elastic energy ``1/2 k_c (d - r)^2`` (the exit speed
    ``sqrt(w^2 + k_c (d - r)^2 / mu)`` of the undamped pair, ``mu = m / 2``, ``w`` its normal
    relative velocity at the start): the full push gives ``h^2 k_c / mu`` times that energy.
    A new contact has no friction within the step (the next force evaluation anchors it).
    Both sides of a pair decide alike (exactly negated differences); each row writes only its
    own slots and particle. Returns how many slots changed."""
    n = 0
    for i in prange(surf.shape[0]):
        p = surf[i]
        for k in range(rs[i], rs[i] + cnt[i]):
            ca = CC[k, C_CA0]
            if ca == 0.0:
                continue
            q = nbr[k]
            wn = 0.0
            for a in range(3):
                wn += (V[a, p] + DV[a, p] - V[a, q] - DV[a, q]) * NC[k, a]
            fp = CC[k, C_E] - (ca / h) * wn
            on = fp > 0.0
            if on == (CC[k, C_ON] != 0.0):
                continue
            n += 1
            sign = 1.0 if on else -1.0
            CC[k, C_ON] = 1.0 if on else 0.0
            CC[k, C_CA] = ca if on else 0.0
            if lag > 0.0:
                # lagged: a pair the step would make pull is left its kernel force (explicit)
                CC[k, C_CT] = CC[k, C_CT0] if on else 0.0
                continue
            if CC[k, C_COUNTED] != 0.0:
                # a pair the kernel pushed keeps the push that returns its stored energy
                fe = CC[k, C_E]
                w0 = (fe - CC[k, C_C0]) * h / ca
                mr = 0.5 * mass
                j = mr * (math.sqrt(w0 * w0 + fe * fe / (CC[k, C_KN0] * mr)) - w0)
                fn = CC[k, C_FN]
                cut = sign * (1.0 - min(fn, j / h) / fn)
                for a in range(3):
                    F[a, p] += cut * (fn * NC[k, a] + CC[k, C_G + a])
                CC[k, C_KN] = CC[k, C_KN0] if on else 0.0
                CC[k, C_CT] = CC[k, C_CT0] if on else 0.0
                CC[k, C_KT] = CC[k, C_KT0] if on else 0.0
            else:
                for a in range(3):
                    F[a, p] += sign * CC[k, C_C0] * NC[k, a]
    return n


def empty_table() -> tuple:
    """``(surf, rs, cnt, nbr, NC, CC)`` of no contacts (the loops are empty)."""
    z = np.zeros(0, np.int32)
    return (z, np.zeros(1, np.int32), z, z, np.zeros((0, 3)), np.zeros((0, WIDTH)))


class ContactTables:
    """The implicit solve's view of a :class:`~softbody_server.physics.collide.ContactTerm`:
    :meth:`update` after every force evaluation (the list may have been rebuilt there),
    :attr:`args` for the solves."""

    def __init__(self):
        self.args = empty_table()
        self.NC = np.zeros((0, 3))
        self.CC = np.zeros((0, WIDTH))

    def update(self, term, X, V, h: float, lag: float = 0.0) -> None:
        rs, cnt, nbr, act, ar = term._lists[0]
        S = nbr.shape[0]
        if self.NC.shape[0] != S:
            self.NC = np.zeros((S, 3))
            self.CC = np.zeros((S, WIDTH))
        contact_table(term.surface_index, X, V, term.par, rs, cnt, nbr, act, ar, float(h),
                      float(lag), self.NC, self.CC)  # fmt: skip
        self.lag = float(lag)
        self.args = (term.surface_index, rs, cnt, nbr, self.NC, self.CC)
        self.h = float(h)
        self.mass = float(term.par[P_M])

    def active_set(self, V, DV, F) -> int:
        """:func:`contact_active_set` on the current tables (0 without contacts)."""
        if self.args[0].shape[0] == 0:
            return 0
        return contact_active_set(*self.args, V, DV, self.h, self.mass, self.lag, F)
