"""Compiled pieces of the implicit-euler solver: the matrix-free PCG solves (parallel
slot-table and serial per-spring); the constraints, floor contacts and friction are in
:mod:`.contact`."""

from __future__ import annotations

import functools

import numpy as np
from numba import njit, prange

from softbody_server.physics.solvers.implicit_euler.contact import (  # noqa: F401 - re-export
    be_constraints,
    be_friction_forces,
    be_new_contacts,
    be_stick_reversed,
)
from softbody_server.physics.solvers.implicit_euler.pairs import _contact_product, _contact_system
from softbody_server.physics.solvers.implicit_euler.volume_slots import (
    cell_dot,
    volume_product,
    volume_system,
)

# ---------------------------------------------------------------------------------------------
# Backward Euler (Baraff & Witkin 1998), matrix-free preconditioned conjugate gradients.
#   (M + h B + h^2 K) dv = h (f + h (df/dx) v),  v+ = v + dv,  x+ = x + h v+
# with, per spring along unit u with length l and rest length L,
#   K_ij = k [u u^T + max(0, 1 - L/l) (I - u u^T)]  (clamped: positive semi-definite),
#   B_ij = b u u^T, and (A y)_i = m y_i + sum_j (h B_ij + h^2 K_ij)(y_i - y_j) (+ h c_drag y_i).
# Frozen particles are constrained (dv = 0) by filtering the residual.


@njit(inline="always")
def _cg_start(R, AP, D, Z, Pd, free, FILTER):
    """The first residual ``R = S (R - A dv0)`` (``AP = A dv0``, filtered here when ``FILTER``),
    ``Z = Pd = R / D``; returns ``r.z``."""
    P = R.shape[1]
    acc = 0.0
    for p in prange(P):
        for a in range(3):
            if FILTER:
                r = (R[a, p] - AP[a, p] * free[a, p]) * free[a, p]
            else:
                r = (R[a, p] - AP[a, p]) * free[a, p]
            R[a, p] = r
            z = r / D[a, p]
            Z[a, p] = z
            Pd[a, p] = z
            acc += r * z
    return acc


@njit(inline="always")
def _cg_update(DV, Pd, R, AP, D, Z, alpha):
    """One conjugate-gradient update: ``DV += alpha Pd``, ``R -= alpha AP``, ``Z = R / D``;
    returns ``r.z``. ``prange`` loops: parallel in the parallel solve, serial elsewhere."""
    P = DV.shape[1]
    acc = 0.0
    for p in prange(P):
        for a in range(3):
            DV[a, p] += alpha * Pd[a, p]
            r = R[a, p] - alpha * AP[a, p]
            R[a, p] = r
            z = r / D[a, p]
            Z[a, p] = z
            acc += r * z
    return acc


@njit(inline="always")
def _cg_direction(Pd, Z, beta):
    """The next search direction ``Pd = Z + beta Pd``."""
    P = Pd.shape[1]
    for p in prange(P):
        for a in range(3):
            Pd[a, p] = Z[a, p] + beta * Pd[a, p]


@njit(inline="always")
def _cg_step(DV, Pd, R, AP, D, Z, rz, pap, it, stop, max_iter):
    """One PCG iteration after the product ``AP = A Pd`` and ``pap = Pd.AP``: the update, then
    (unless ``r.z <= stop`` or ``max_iter`` is reached) the next direction. Returns
    ``(r.z, iterations, done)``."""
    alpha = rz / pap
    acc = _cg_update(DV, Pd, R, AP, D, Z, alpha)
    it += 1
    if acc <= stop or it >= max_iter:
        return acc, it, True
    beta = acc / rz
    _cg_direction(Pd, Z, beta)
    return acc, it, False


@njit(inline="always")
def _slot_spring(kk, p, k, slot_rest, rest_tab, kscale_tab, use_table):
    """``(stiffness [N/m], rest length [m])`` of particle ``p``'s spring in slot ``kk``."""
    if use_table:
        return k * kscale_tab[kk, p], rest_tab[kk, p]
    return k, slot_rest[kk]


@njit(inline="always")
def _axis(X, p, j):
    """``X[:, j] - X[:, p]``."""
    return X[0, j] - X[0, p], X[1, j] - X[1, p], X[2, j] - X[2, p]


@njit(inline="always")
def _slot_system(X, V, F, nbr, slot_rest, rest_tab, kscale_tab, use_table, k, b, h, md, D, R):
    """Per spring end, ``(h B + h^2 K) = ca u u^T + ci I``: the Jacobi diagonal ``D`` (from
    ``md``) and the right-hand side ``R = h (f - h K v)``; a ``prange`` loop over particles."""
    P = X.shape[1]
    K = nbr.shape[0]
    for p in prange(P):
        dxx = md
        dyy = md
        dzz = md
        kvx = 0.0
        kvy = 0.0
        kvz = 0.0
        for kk in range(K):
            j = nbr[kk, p]
            if j == p:
                continue
            dx, dy, dz = _axis(X, p, j)
            l = np.sqrt(dx * dx + dy * dy + dz * dz)
            if l <= 0.0:
                continue
            ux = dx / l
            uy = dy / l
            uz = dz / l
            ks, L = _slot_spring(kk, p, k, slot_rest, rest_tab, kscale_tab, use_table)
            alpha = max(0.0, 1.0 - L / l)
            ca = h * b + h * h * ks * (1.0 - alpha)
            ci = h * h * ks * alpha
            dxx += ca * ux * ux + ci
            dyy += ca * uy * uy + ci
            dzz += ca * uz * uz + ci
            wx = V[0, p] - V[0, j]
            wy = V[1, p] - V[1, j]
            wz = V[2, p] - V[2, j]
            uw = ux * wx + uy * wy + uz * wz
            ka = ks * (1.0 - alpha)
            kvx += ka * uw * ux + ks * alpha * wx
            kvy += ka * uw * uy + ks * alpha * wy
            kvz += ka * uw * uz + ks * alpha * wz
        D[0, p] = dxx
        D[1, p] = dyy
        D[2, p] = dzz
        R[0, p] = h * (F[0, p] - h * kvx)
        R[1, p] = h * (F[1, p] - h * kvy)
        R[2, p] = h * (F[2, p] - h * kvz)


@njit(inline="always")
def _slot_product(X, Y, nbr, slot_rest, rest_tab, kscale_tab, use_table, free, k, b, h, md, AP):
    """``AP = S A Y`` (filtered by ``free``), the spring axes re-evaluated from ``X`` from both
    ends of every spring; a ``prange`` loop over particles."""
    P = X.shape[1]
    K = nbr.shape[0]
    for p in prange(P):
        ox = md * Y[0, p]
        oy = md * Y[1, p]
        oz = md * Y[2, p]
        for kk in range(K):
            j = nbr[kk, p]
            if j == p:
                continue
            dx, dy, dz = _axis(X, p, j)
            l2 = dx * dx + dy * dy + dz * dz
            if l2 <= 0.0:
                continue
            inv_l = 1.0 / np.sqrt(l2)
            ux = dx * inv_l
            uy = dy * inv_l
            uz = dz * inv_l
            ks, L = _slot_spring(kk, p, k, slot_rest, rest_tab, kscale_tab, use_table)
            alpha = max(0.0, 1.0 - L * inv_l)
            wx = Y[0, p] - Y[0, j]
            wy = Y[1, p] - Y[1, j]
            wz = Y[2, p] - Y[2, j]
            cu = (h * b + h * h * ks * (1.0 - alpha)) * (ux * wx + uy * wy + uz * wz)
            ci = h * h * ks * alpha
            ox += cu * ux + ci * wx
            oy += cu * uy + ci * wy
            oz += cu * uz + ci * wz
        AP[0, p] = ox * free[0, p]
        AP[1, p] = oy * free[1, p]
        AP[2, p] = oz * free[2, p]


@functools.cache
def be_solver(parallel: bool):
    """The backward-Euler PCG solve, one compiled function (serial or parallel loops inline).

    ``solve(X, V, F, nbr, slot_rest, rest_tab, kscale_tab, use_table, free, k, b, m, h, drag,
    rtol, max_iter, DV, D, R, Z, Pd, AP, vcells, Gv, W, vpc, vT, csurf, crs, ccnt, cnbr, NC, CC)
    -> iterations``, all float64:
    ``X, V (3, P)`` [m, m/s]; ``F (3, P)`` forces at (x, v) [N]; ``free (3, P)`` the filter
    (1 free, 0 constrained: that entry of ``DV`` keeps its initial value); ``DV (3, P)`` initial
    guess in, velocity change [m/s] out; ``D, R, Z, Pd, AP (3, P)`` work. The matrix is never
    stored: each product (:func:`_slot_product`) re-evaluates the spring axes from ``X`` (no
    (K, P) tables). Converged when ``r.z <= rtol^2 b.D^-1.b`` (preconditioned residual relative
    to the right-hand side, so a good initial guess converges in fewer iterations, possibly none).
    ``vcells, Gv, W``: the volume term's tables as in :func:`be_solve_springs`, ``vpc (8, P)
    int32`` each particle's row of them per corner (-1: none) and ``vT (L,)`` work: the term is
    added in two race-free passes per product (:mod:`.volume_slots`); no rows (and a ``(0, 0)``
    ``vpc``) without the term. ``csurf .. CC``: the body-body contacts' tables (:mod:`.pairs`;
    empty without them).
    """
    PAR = parallel

    @njit(parallel=PAR, fastmath=True, cache=True, nogil=True, error_model="numpy")
    def solve(X, V, F, nbr, slot_rest, rest_tab, kscale_tab, use_table, free, k, b, m, h, drag,
              rtol, max_iter, DV, D, R, Z, Pd, AP, vcells, Gv, W, vpc, vT, csurf, crs, ccnt,
              cnbr, NC, CC):  # fmt: skip
        _par = PAR  # referenced so that the closure (numba's cache key) differs per variant
        P = X.shape[1]
        md = m + h * drag
        vol = vcells.shape[0] > 0
        # 1. the Jacobi diagonal D and the right-hand side R = h (f - h K v)
        _slot_system(X, V, F, nbr, slot_rest, rest_tab, kscale_tab, use_table, k, b, h, md, D, R)
        if vol:
            volume_system(V, vcells, Gv, W, vpc, vT, D, R)
        _contact_system(V, csurf, crs, ccnt, cnbr, NC, CC, -h * h, D, R)
        rb = 0.0
        for p in prange(P):
            for a in range(3):
                rb += R[a, p] * R[a, p] * free[a, p] / D[a, p]
        it = 0
        first = True
        rz0 = max(rb, 1e-300)  # convergence is relative to the right-hand side
        rz = 0.0
        # 2. filtered PCG; iteration -1 computes r0 = S (b - A dv0)
        while True:
            Y = DV if first else Pd
            _slot_product(X, Y, nbr, slot_rest, rest_tab, kscale_tab, use_table, free, k, b, h,
                          md, AP)  # fmt: skip
            if vol:
                volume_product(Y, vcells, Gv, W, vpc, vT, free, AP)
            _contact_product(Y, csurf, crs, ccnt, cnbr, NC, CC, free, AP)
            if first:
                first = False
                rz = _cg_start(R, AP, D, Z, Pd, free, False)  # AP is filtered already
                if rz <= rtol * rtol * rz0 or rz <= 1e-300:
                    break
                continue
            pap = 0.0
            for p in prange(P):
                pap += Pd[0, p] * AP[0, p] + Pd[1, p] * AP[1, p] + Pd[2, p] * AP[2, p]
            if pap <= 0.0:
                break
            rz, it, done = _cg_step(DV, Pd, R, AP, D, Z, rz, pap, it, rtol * rtol * rz0, max_iter)
            if done:
                break
        return it

    return solve


@njit(inline="always")
def _scatter(A, i, j, tx, ty, tz):
    """A spring's term ``t`` into both of its ends: ``A[:, i] += t``, ``A[:, j] -= t``."""
    A[0, i] += tx
    A[1, i] += ty
    A[2, i] += tz
    A[0, j] -= tx
    A[1, j] -= ty
    A[2, j] -= tz


@njit(inline="always")
def _spring_system(X, V, springs, rest, kscale, k, b, h, md, D, KV, U, CA, CI):
    """Per spring, its axis ``U`` and coefficients ``CA, CI`` (``h B + h^2 K = CA u u^T + CI I``),
    scattered to both ends: the Jacobi diagonal ``D`` (from ``md``) and ``KV = K v``."""
    P = X.shape[1]
    S = springs.shape[0]
    for p in range(P):
        for a in range(3):
            D[a, p] = md
            KV[a, p] = 0.0  # K v accumulator for the right-hand side
    for q in range(S):
        i = springs[q, 0]
        j = springs[q, 1]
        dx = X[0, j] - X[0, i]
        dy = X[1, j] - X[1, i]
        dz = X[2, j] - X[2, i]
        l2 = dx * dx + dy * dy + dz * dz
        if l2 <= 0.0:
            U[q, 0] = 0.0
            U[q, 1] = 0.0
            U[q, 2] = 0.0
            CA[q] = 0.0
            CI[q] = 0.0
            continue
        inv_l = 1.0 / np.sqrt(l2)
        ux = dx * inv_l
        uy = dy * inv_l
        uz = dz * inv_l
        ks = k * kscale[q]
        alpha = max(0.0, 1.0 - rest[q] * inv_l)
        ca = h * b + h * h * ks * (1.0 - alpha)
        ci = h * h * ks * alpha
        U[q, 0] = ux
        U[q, 1] = uy
        U[q, 2] = uz
        CA[q] = ca
        CI[q] = ci
        dd0 = ca * ux * ux + ci
        dd1 = ca * uy * uy + ci
        dd2 = ca * uz * uz + ci
        D[0, i] += dd0
        D[1, i] += dd1
        D[2, i] += dd2
        D[0, j] += dd0
        D[1, j] += dd1
        D[2, j] += dd2
        wx = V[0, i] - V[0, j]
        wy = V[1, i] - V[1, j]
        wz = V[2, i] - V[2, j]
        kuw = ks * (1.0 - alpha) * (ux * wx + uy * wy + uz * wz)
        ka = ks * alpha
        tx = kuw * ux + ka * wx
        ty = kuw * uy + ka * wy
        tz = kuw * uz + ka * wz
        _scatter(KV, i, j, tx, ty, tz)


@njit(inline="always")
def _volume_system(V, vcells, Gv, W, h, D, KV):
    """The volume term's Gauss-Newton block ``W g g^T`` per cell: its diagonal into ``D`` and
    ``h^2 K_vol v`` folded into the spring term's ``h K v`` accumulator ``KV`` (R = h (F - h KV)).
    """
    for q in range(vcells.shape[0]):
        gv = 0.0
        for kk in range(8):
            p = vcells[q, kk]
            for a in range(3):
                g = Gv[q, kk, a]
                D[a, p] += W[q] * g * g
                gv += g * V[a, p]
        t = W[q] * gv / (h * h)
        for kk in range(8):
            p = vcells[q, kk]
            for a in range(3):
                KV[a, p] += t * Gv[q, kk, a]


@njit(inline="always")
def _volume_product(Y, vcells, Gv, W, AP):
    """``AP += sum_q W[q] g_q (g_q . Y)``: the volume term's part of ``A Y``."""
    for q in range(vcells.shape[0]):
        t = W[q] * cell_dot(Y, vcells, Gv, q)
        for kk in range(8):
            p = vcells[q, kk]
            for a in range(3):
                AP[a, p] += t * Gv[q, kk, a]


@njit(inline="always")
def _spring_product(Y, springs, md, U, CA, CI, AP):
    """``AP = A Y`` (unfiltered) from the per-spring axes and coefficients."""
    P = Y.shape[1]
    S = springs.shape[0]
    for p in range(P):
        for a in range(3):
            AP[a, p] = md * Y[a, p]
    for q in range(S):
        i = springs[q, 0]
        j = springs[q, 1]
        wx = Y[0, i] - Y[0, j]
        wy = Y[1, i] - Y[1, j]
        wz = Y[2, i] - Y[2, j]
        ux = U[q, 0]
        uy = U[q, 1]
        uz = U[q, 2]
        cu = CA[q] * (ux * wx + uy * wy + uz * wz)
        ci = CI[q]
        tx = cu * ux + ci * wx
        ty = cu * uy + ci * wy
        tz = cu * uz + ci * wz
        _scatter(AP, i, j, tx, ty, tz)


@njit(fastmath=True, cache=True, nogil=True, error_model="numpy")
def be_solve_springs(X, V, F, springs, rest, kscale, free, k, b, m, h, drag, rtol, max_iter,
                     DV, D, R, Z, Pd, AP, U, CA, CI, vcells, Gv, W, csurf, crs, ccnt, cnbr, NC,
                     CC):  # fmt: skip
    """Serial backward-Euler PCG over the spring list (each spring once, scattered to both ends).

    Same system, filter and convergence rule as :func:`be_solver`, but the spring axes ``U (S, 3)``
    and coefficients ``CA, CI (S,)`` are evaluated once per solve (:func:`_spring_system`), so a
    product (:func:`_spring_product`) costs ~20 flops per spring instead of a square root and a
    division per spring end (4x faster at 13^3).
    ``springs (S, 2) int32``, ``rest (S,)`` [m], ``kscale (S,)``; other arguments as there.

    The volume term (``[effects.volume]``) is part of the matrix: per cell ``q`` with corners
    ``vcells[q] (8,)``, ``Gv[q] (8, 3)`` = dJ/dx and ``W[q] = h^2 kappa V0``
    (``physics.volume.volume_jacobians``), ``A += W g g^T`` (Gauss-Newton), in the diagonal,
    the right-hand side's ``- h^2 K v`` and every product (:func:`_volume_system`,
    :func:`_volume_product`). ``F`` already holds its force.
    The body-body contacts likewise (``csurf, crs, ccnt, cnbr, NC, CC``: :mod:`.pairs`).
    Empty arrays (no term): the loops are empty, the arithmetic is unchanged.
    """
    P = X.shape[1]
    md = m + h * drag
    _spring_system(X, V, springs, rest, kscale, k, b, h, md, D, AP, U, CA, CI)
    _volume_system(V, vcells, Gv, W, h, D, AP)
    _contact_system(V, csurf, crs, ccnt, cnbr, NC, CC, 1.0, D, AP)
    rb = 0.0
    for p in range(P):
        for a in range(3):
            r = h * (F[a, p] - h * AP[a, p])
            R[a, p] = r
            rb += r * r * free[a, p] / D[a, p]
    it = 0
    rz0 = max(rb, 1e-300)  # convergence is relative to the right-hand side
    rz = 0.0
    first = True
    while True:
        Y = DV if first else Pd
        _spring_product(Y, springs, md, U, CA, CI, AP)
        _volume_product(Y, vcells, Gv, W, AP)
        _contact_product(Y, csurf, crs, ccnt, cnbr, NC, CC, free, AP)
        if first:
            first = False
            rz = _cg_start(R, AP, D, Z, Pd, free, True)
            if rz <= rtol * rtol * rz0 or rz <= 1e-300:
                break
            continue
        pap = 0.0
        for p in range(P):
            for a in range(3):
                ap = AP[a, p] * free[a, p]
                AP[a, p] = ap
                pap += Pd[a, p] * ap
        if pap <= 0.0:
            break
        rz, it, done = _cg_step(DV, Pd, R, AP, D, Z, rz, pap, it, rtol * rtol * rz0, max_iter)
        if done:
            break
    return it
